//! Twin of `shaders/encoding.wgsl`: PE_L(v) = [v, sin(v 2^l) (d-major), cos(v 2^l)].

pub fn encoded_width(dims: usize, n_freqs: usize) -> usize {
    dims * (1 + 2 * n_freqs)
}

pub fn positional_encoding(input: &[f64], dims: usize, n_freqs: usize) -> Vec<f64> {
    let w = encoded_width(dims, n_freqs);
    let mut out = vec![0.0; input.len() / dims * w];
    for (row, v) in input.chunks_exact(dims).enumerate() {
        let o = &mut out[row * w..(row + 1) * w];
        for d in 0..dims {
            o[d] = v[d];
            for l in 0..n_freqs {
                let a = v[d] * (1u64 << l) as f64;
                o[dims + d * n_freqs + l] = a.sin();
                o[dims + dims * n_freqs + d * n_freqs + l] = a.cos();
            }
        }
    }
    out
}

pub fn positional_encoding_backward(
    input: &[f64],
    dims: usize,
    n_freqs: usize,
    grad_out: &[f64],
) -> Vec<f64> {
    let w = encoded_width(dims, n_freqs);
    let mut g = vec![0.0; input.len()];
    for (row, v) in input.chunks_exact(dims).enumerate() {
        let go = &grad_out[row * w..(row + 1) * w];
        for d in 0..dims {
            let mut acc = go[d];
            for l in 0..n_freqs {
                let f = (1u64 << l) as f64;
                let a = v[d] * f;
                acc += f
                    * (a.cos() * go[dims + d * n_freqs + l]
                        - a.sin() * go[dims + dims * n_freqs + d * n_freqs + l]);
            }
            g[row * dims + d] = acc;
        }
    }
    g
}

/// The MLP kernels' fused input encoding (`encode_input` in `shaders/mlp_layout.wgsl`):
/// rows of `enc.raw_width()` raw values to rows of `enc.encoded_width()`.
pub fn encode_rows(enc: &crate::shared::InputEncoding, raw: &[f64]) -> Vec<f64> {
    let (rw, ew) = (enc.raw_width(), enc.encoded_width());
    let mut out = Vec::with_capacity(raw.len() / rw * ew);
    for row in raw.chunks_exact(rw) {
        for (seg, (r0, _)) in enc.segments.iter().zip(enc.starts()) {
            out.extend(positional_encoding(
                &row[r0..r0 + seg.dims],
                seg.dims,
                seg.freqs,
            ));
        }
    }
    out
}
