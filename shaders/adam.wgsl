// Adam update of one flat parameter array (one parameter group, one learning rate), in
// PyTorch's form, as the NDVG reference uses it:
//   m = b1 m + (1 - b1) g;  v = b2 v + (1 - b2) g^2
//   p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
// The host folds the step into the two bias corrections and the decayed learning rate.
// With skip_zero_grad, elements whose gradient is exactly zero this step keep their
// parameter and both moments (the reference's masked update for sparse voxel grids).
// Guards, unlike PyTorch: an element whose gradient is not finite keeps its parameter and
// moments (one NaN would poison its moments for good), and |g| is clamped to GRAD_LIMIT so
// that g^2 stays finite in f32 (a 1e30 spike would make v infinite and freeze the element).
#import common

const WG: u32 = 256u;
// shared::ADAM_GRAD_LIMIT.
const GRAD_LIMIT: f32 = 1e18;

struct Params {
    n: u32,
    skip_zero_grad: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bias_correction1: f32,   // 1 - beta1^t
    bias_correction2: f32,   // 1 - beta2^t
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> moment1: array<f32>;
@group(0) @binding(4) var<storage, read_write> moment2: array<f32>;

@compute @workgroup_size(WG)
fn step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= P.n { return; }
    let raw = grad[i];
    // Exponent bits all set: infinite or NaN (a bit test, which no float optimisation
    // may assume away).
    if (bitcast<u32>(raw) & 0x7f800000u) == 0x7f800000u { return; }
    if P.skip_zero_grad != 0u && raw == 0.0 { return; }
    let g = clamp(raw, -GRAD_LIMIT, GRAD_LIMIT);
    let m = P.beta1 * moment1[i] + (1.0 - P.beta1) * g;
    let v = P.beta2 * moment2[i] + (1.0 - P.beta2) * g * g;
    moment1[i] = m;
    moment2[i] = v;
    let denom = sqrt(v) / sqrt(P.bias_correction2) + P.eps;
    param[i] -= (P.lr / P.bias_correction1) * m / denom;
}
