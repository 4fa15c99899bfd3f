//! Twin of `shaders/adam.wgsl`.

pub use crate::shared::AdamHyper;
use crate::shared::ADAM_GRAD_LIMIT;

/// One Adam step at step number `t` (1-based).
pub fn adam_step(
    h: &AdamHyper,
    t: u32,
    param: &mut [f64],
    grad: &[f64],
    m: &mut [f64],
    v: &mut [f64],
) {
    adam_step_scaled(h, t, None, param, grad, m, v)
}

/// [`adam_step`] with element i's rate multiplied by `lr_scale[i]` where given.
pub fn adam_step_scaled(
    h: &AdamHyper,
    t: u32,
    lr_scale: Option<&[f64]>,
    param: &mut [f64],
    grad: &[f64],
    m: &mut [f64],
    v: &mut [f64],
) {
    let bc1 = 1.0 - h.beta1.powi(t as i32);
    let bc2 = 1.0 - h.beta2.powi(t as i32);
    for i in 0..param.len() {
        // Not finite: the element keeps its parameter and moments; huge: clamped so that
        // g^2 stays finite in f32 (as the shader does).
        if !grad[i].is_finite() || h.skip_zero_grad && grad[i] == 0.0 {
            continue;
        }
        let g = grad[i].clamp(-ADAM_GRAD_LIMIT, ADAM_GRAD_LIMIT);
        m[i] = h.beta1 * m[i] + (1.0 - h.beta1) * g;
        v[i] = h.beta2 * v[i] + (1.0 - h.beta2) * g * g;
        let lr = h.lr * lr_scale.map_or(1.0, |s| s[i]);
        param[i] -= lr / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + h.eps);
    }
}
