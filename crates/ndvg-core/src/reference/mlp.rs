//! Twin of `shaders/mlp.wgsl`: IN -> HIDDEN (ReLU, n_layers - 1 times) -> OUT (linear).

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
    pub const DEFORMATION: MlpShape = MlpShape { in_dim: 88, hidden: 64, n_layers: 4, out_dim: 4 };
    /// NDVG's fine-stage colour network: 72 -> 128 -> 128 -> 3.
    pub const COLOR: MlpShape = MlpShape { in_dim: 72, hidden: 128, n_layers: 3, out_dim: 3 };

    /// (in, out) of each linear layer.
    pub fn layers(&self) -> Vec<(usize, usize)> {
        (0..self.n_layers)
            .map(|l| {
                let i = if l == 0 { self.in_dim } else { self.hidden };
                let o = if l + 1 == self.n_layers { self.out_dim } else { self.hidden };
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
