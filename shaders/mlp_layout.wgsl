// The MLP family's shared layout (imported by mlp.wgsl and mlp_subgroups.wgsl): an MLP
// IN_DIM -> HIDDEN (x N_LAYERS-1, ReLU) -> OUT_DIM (linear). Constants injected by the host:
// IN_DIM, HIDDEN, OUT_DIM, N_LAYERS (multiples of 4 except OUT_DIM), plus each kernel file's own.
//
// Flag ENCODED_INPUT: the input rows are raw values and the kernels positionally encode
// them as they load a row (`encode_input`), so no encoded matrix is written or read. Host
// constants ENC_D0..3, ENC_L0..3 (each segment's raw columns and frequencies; 0 columns for
// an unused one), ENC_SRC0..3 and ENC_COL0..3 (its first raw and encoded column). The
// input gradient stays in encoded columns (grad_input, with its own stride and offset).
//
// Parameters are one flat array, PyTorch Linear order per layer: W (out x in, row-major),
// then b (out). All offsets are multiples of 4, so the array is read as vec4s.
//
// Both backward kernels recompute the forward activations of their rows (no activation
// storage) and accumulate weight gradients into a per-workgroup slot (each workgroup loops
// over many row tiles and is the only writer of its slot, so no atomics); `reduce_slots`
// (mlp.wgsl) then sums the slots into the parameter gradient.
#import common

// The widest vector a row holds: a layer's input or output (the last layer's may be the widest).
const OUT_V4: u32 = (OUT_DIM + 3u) / 4u;
const MAXW: u32 = max(max(IN_DIM, HIDDEN), 4u * OUT_V4);
const MAXV: u32 = MAXW / 4u;
const GMAXV: u32 = max(HIDDEN / 4u, OUT_V4);
const ACT_V4: u32 = IN_DIM / 4u + (N_LAYERS - 1u) * (HIDDEN / 4u);

struct Params {
    n_rows: u32,
    in_stride: u32,
    in_offset: u32,
    out_stride: u32,
    out_offset: u32,
    // Input-gradient columns the backward writes, in vec4s from column 0 (0: none).
    input_grad_v4: u32,
    n_slots: u32,
    n_params_v4: u32,
    // grad_input's layout (the input's, unless the input is encoded).
    gin_stride: u32,
    gin_offset: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> params: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> input: array<f32>;
@group(0) @binding(3) var<storage, read_write> output: array<f32>;
@group(0) @binding(4) var<storage, read> grad_output: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad_input: array<f32>;
@group(0) @binding(6) var<storage, read_write> slots: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> grad_params: array<vec4<f32>>;

fn layer_in(l: u32) -> u32 { return select(HIDDEN, IN_DIM, l == 0u); }
fn layer_out(l: u32) -> u32 { return select(HIDDEN, OUT_DIM, l + 1u == N_LAYERS); }
fn round4(x: u32) -> u32 { return (x + 3u) & ~3u; }
fn weight_offset(l: u32) -> u32 {
    if l == 0u { return 0u; }
    return IN_DIM * HIDDEN + HIDDEN + (l - 1u) * (HIDDEN * HIDDEN + HIDDEN);
}
fn bias_offset(l: u32) -> u32 { return weight_offset(l) + layer_in(l) * layer_out(l); }
fn act_offset(l: u32) -> u32 {
    if l == 0u { return 0u; }
    return IN_DIM / 4u + (l - 1u) * (HIDDEN / 4u);
}
fn hsum(v: vec4<f32>) -> f32 { return v.x + v.y + v.z + v.w; }

fn param(i: u32) -> f32 { return params[i / 4u][i % 4u]; }

#ifdef ENCODED_INPUT
// Segment K of the encoded row: its ENC_DK raw values at base + ENC_SRCK into columns
// ENC_COLK.., then their sines and cosines at 2^l (l < ENC_LK), in the layout of
// encoding.wgsl. Unrolled: every column index is a constant, so the row stays in registers.
#macro ENCODE_SEGMENT K
#unroll d ENC_D$K
    {
        var v = 0.0;
        if valid { v = input[base + ENC_SRC$K + $du]; }
        (*x)[(ENC_COL$K + $du) / 4u][(ENC_COL$K + $du) % 4u] = v;
#unroll l ENC_L$K
        {
            let a = v * f32(1u << $lu);
            (*x)[(ENC_COL$K + ENC_D$K + $du * ENC_L$K + $lu) / 4u][(ENC_COL$K + ENC_D$K + $du * ENC_L$K + $lu) % 4u] = sin(a);
            (*x)[(ENC_COL$K + ENC_D$K * (1u + ENC_L$K) + $du * ENC_L$K + $lu) / 4u][(ENC_COL$K + ENC_D$K * (1u + ENC_L$K) + $du * ENC_L$K + $lu) % 4u] = cos(a);
        }
#endunroll
    }
#endunroll
#endmacro

// The encoded input row whose raw values start at `base` (zeros for an invalid row), as
// IN_DIM / 4 vec4s of *x.
fn encode_input(base: u32, valid: bool, x: ptr<function, array<vec4<f32>, MAXV>>) {
#expand ENCODE_SEGMENT 0
#expand ENCODE_SEGMENT 1
#expand ENCODE_SEGMENT 2
#expand ENCODE_SEGMENT 3
}
#endif
