//! Twin of `shaders/adam.wgsl`.

pub use crate::shared::AdamHyper;

/// One Adam step at step number `t` (1-based).
pub fn adam_step(h: &AdamHyper, t: u32, param: &mut [f64], grad: &[f64], m: &mut [f64], v: &mut [f64]) {
    let bc1 = 1.0 - h.beta1.powi(t as i32);
    let bc2 = 1.0 - h.beta2.powi(t as i32);
    for i in 0..param.len() {
        let g = grad[i];
        if h.skip_zero_grad && g == 0.0 {
            continue;
        }
        m[i] = h.beta1 * m[i] + (1.0 - h.beta1) * g;
        v[i] = h.beta2 * v[i] + (1.0 - h.beta2) * g * g;
        param[i] -= h.lr / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + h.eps);
    }
}
