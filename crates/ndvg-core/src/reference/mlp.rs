//! Twin of `shaders/mlp.wgsl`: IN -> HIDDEN (ReLU, n_layers - 1 times) -> OUT (linear).

pub use crate::shared::MlpShape;

fn layer(params: &[f64], w: usize, b: usize, nin: usize, nout: usize, x: &[f64], relu: bool) -> Vec<f64> {
    (0..nout)
        .map(|o| {
            let s = params[b + o] + (0..nin).map(|i| params[w + o * nin + i] * x[i]).sum::<f64>();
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
pub fn mlp_backward(shape: &MlpShape, params: &[f64], input: &[f64], grad_out: &[f64]) -> (Vec<f64>, Vec<f64>) {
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
            let mut gin: Vec<f64> = (0..nin).map(|i| (0..nout).map(|o| params[w + o * nin + i] * g[o]).sum()).collect();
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
