//! Twin of `shaders/mlp.wgsl`: IN -> HIDDEN (ReLU, n_layers - 1 times) -> OUT (linear).

pub use crate::shared::MlpShape;

/// The dot product of `a` and `b` in four running sums: the finite-difference tests spend
/// most of their time here, and one running sum waits on each addition before the next.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let ((a4, a_tail), (b4, b_tail)) = (a.as_chunks::<4>(), b.as_chunks::<4>());
    let mut s = [0.0f64; 4];
    for (p, v) in a4.iter().zip(b4) {
        s = [
            s[0] + p[0] * v[0],
            s[1] + p[1] * v[1],
            s[2] + p[2] * v[2],
            s[3] + p[3] * v[3],
        ];
    }
    let tail: f64 = a_tail.iter().zip(b_tail).map(|(p, v)| p * v).sum();
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

fn layer(
    params: &[f64],
    w: usize,
    b: usize,
    nin: usize,
    nout: usize,
    x: &[f64],
    relu: bool,
) -> Vec<f64> {
    params[w..w + nout * nin]
        .chunks_exact(nin)
        .zip(&params[b..b + nout])
        .map(|(weights, bias)| {
            let s = bias + dot(weights, &x[..nin]);
            if relu {
                s.max(0.0)
            } else {
                s
            }
        })
        .collect()
}

/// Outputs [n][out_dim] for inputs [n][in_dim].
pub fn mlp_forward(shape: &MlpShape, params: &[f64], input: &[f64]) -> Vec<f64> {
    let dims = shape.layers();
    let offs = shape.offsets();
    let mut out = Vec::new();
    for row in input.chunks_exact(shape.in_dim) {
        let mut x = row.to_vec();
        for (l, ((nin, nout), (w, b))) in dims.iter().zip(&offs).enumerate() {
            x = layer(params, *w, *b, *nin, *nout, &x, l + 1 < shape.n_layers);
        }
        out.extend(x);
    }
    out
}

/// Gradients of sum(grad_out * outputs) with respect to the parameters and the inputs.
pub fn mlp_backward(
    shape: &MlpShape,
    params: &[f64],
    input: &[f64],
    grad_out: &[f64],
) -> (Vec<f64>, Vec<f64>) {
    let dims = shape.layers();
    let offs = shape.offsets();
    let mut gp = vec![0.0; shape.n_params()];
    let mut gi = Vec::with_capacity(input.len());
    for (r, row) in input.chunks_exact(shape.in_dim).enumerate() {
        let mut acts = vec![row.to_vec()];
        for l in 0..shape.n_layers - 1 {
            let (nin, nout) = dims[l];
            let (w, b) = offs[l];
            let y = layer(params, w, b, nin, nout, &acts[l], true);
            acts.push(y);
        }
        let mut g = grad_out[r * shape.out_dim..(r + 1) * shape.out_dim].to_vec();
        for l in (0..shape.n_layers).rev() {
            let (nin, nout) = dims[l];
            let (w, b) = offs[l];
            let x = &acts[l];
            for o in 0..nout {
                gp[b + o] += g[o];
                for i in 0..nin {
                    gp[w + o * nin + i] += g[o] * x[i];
                }
            }
            let mut gin: Vec<f64> = (0..nin)
                .map(|i| (0..nout).map(|o| params[w + o * nin + i] * g[o]).sum())
                .collect();
            if l > 0 {
                for i in 0..nin {
                    if x[i] <= 0.0 {
                        gin[i] = 0.0;
                    }
                }
            }
            g = gin;
        }
        gi.extend(g);
    }
    (gp, gi)
}
