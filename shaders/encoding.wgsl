// Positional encoding PE_L(v) = [v, sin(v * 2^l), cos(v * 2^l)] for l = 0..L-1 (no pi factor),
// laid out as in the reference: D raw values, then D*L sines (index d*L + l), then D*L cosines.
// Inputs and outputs are rows of wider matrices (stride + column offset), so several
// encodings can be written side by side into one MLP input row.
#import common

const WG: u32 = 64u;

struct Params {
    n_rows: u32,
    dims: u32,          // D
    n_freqs: u32,       // L
    in_stride: u32,
    in_offset: u32,
    out_stride: u32,
    out_offset: u32,
    accumulate: u32,    // backward: 1 adds into grad_in instead of overwriting
    gin_stride: u32,    // backward: grad_input's layout
    gin_offset: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read_write> output: array<f32>;
@group(0) @binding(3) var<storage, read> grad_output: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_input: array<f32>;

@compute @workgroup_size(WG)
fn forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_index(gid, nwg, WG);
    if n >= P.n_rows { return; }
    let base = n * P.out_stride + P.out_offset;
    let dl = P.dims * P.n_freqs;
    for (var d = 0u; d < P.dims; d++) {
        let v = input[n * P.in_stride + P.in_offset + d];
        output[base + d] = v;
        var freq = 1.0;
        for (var l = 0u; l < P.n_freqs; l++) {
            let a = v * freq;
            output[base + P.dims + d * P.n_freqs + l] = sin(a);
            output[base + P.dims + dl + d * P.n_freqs + l] = cos(a);
            freq *= 2.0;
        }
    }
}

@compute @workgroup_size(WG)
fn backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_index(gid, nwg, WG);
    if n >= P.n_rows { return; }
    let base = n * P.out_stride + P.out_offset;
    let dl = P.dims * P.n_freqs;
    for (var d = 0u; d < P.dims; d++) {
        let v = input[n * P.in_stride + P.in_offset + d];
        let at = n * P.gin_stride + P.gin_offset + d;
        var g = grad_output[base + d];
        var freq = 1.0;
        for (var l = 0u; l < P.n_freqs; l++) {
            let a = v * freq;
            g += freq * (cos(a) * grad_output[base + P.dims + d * P.n_freqs + l]
                       - sin(a) * grad_output[base + P.dims + dl + d * P.n_freqs + l]);
            freq *= 2.0;
        }
        if P.accumulate != 0u { g += grad_input[at]; }
        grad_input[at] = g;
    }
}
