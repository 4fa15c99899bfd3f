// Adam update of one flat parameter array (one parameter group, one learning rate), in
// PyTorch's form, as the NDVG reference uses it:
//   m = b1 m + (1 - b1) g;  v = b2 v + (1 - b2) g^2
//   p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
// The host folds the step into the two bias corrections and the decayed learning rate.
// With skip_zero_grad, elements whose gradient is exactly zero this step keep their
// parameter and both moments (the reference's masked update for sparse voxel grids). With
// lr_scaled, element i's rate is lr x lr_scale[i] (the reference's per-voxel rate).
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
    // Slots of `guard` to consult: any set means this step is not applied (0: unguarded).
    guard_len: u32,
    // 1: multiply element i's rate by lr_scale[i].
    lr_scaled: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> moment1: array<f32>;
@group(0) @binding(4) var<storage, read_write> moment2: array<f32>;
// The step guard: one slot per parameter group, set by check_finite where a gradient
// of the group is NaN or infinite this step.
@group(0) @binding(5) var<storage, read_write> guard: array<atomic<u32>>;

// check_finite: which slot the checked gradient's group sets. tally_guard: n = groups.
struct GuardParams {
    n: u32,
    slot: u32,
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(6) var<uniform> G: GuardParams;
// Per group, the steps not applied because of it; the last entry counts the steps.
@group(0) @binding(7) var<storage, read_write> totals: array<u32>;
// Per-element factors of the learning rate (read where P.lr_scaled is 1).
@group(0) @binding(8) var<storage, read> lr_scale: array<f32>;

fn non_finite(x: f32) -> bool {
    // Exponent bits all set: infinite or NaN (a bit test, which no float optimisation
    // may assume away).
    return (bitcast<u32>(x) & 0x7f800000u) == 0x7f800000u;
}

@compute @workgroup_size(WG)
fn step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= P.n { return; }
    for (var k = 0u; k < P.guard_len; k++) {
        if atomicLoad(&guard[k]) != 0u { return; }
    }
    let raw = grad[i];
    if non_finite(raw) { return; }
    if P.skip_zero_grad != 0u && raw == 0.0 { return; }
    let g = clamp(raw, -GRAD_LIMIT, GRAD_LIMIT);
    let m = P.beta1 * moment1[i] + (1.0 - P.beta1) * g;
    let v = P.beta2 * moment2[i] + (1.0 - P.beta2) * g * g;
    moment1[i] = m;
    moment2[i] = v;
    let denom = sqrt(v) / sqrt(P.bias_correction2) + P.eps;
    var lr = P.lr;
    if P.lr_scaled != 0u { lr *= lr_scale[i]; }
    param[i] -= (lr / P.bias_correction1) * m / denom;
}

// Sets the guard slot of the checked gradient's group where any of its values is not finite.
@compute @workgroup_size(WG)
fn check_finite(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= G.n { return; }
    if non_finite(grad[i]) { atomicOr(&guard[G.slot], 1u); }
}

// After the step: adds the set slots to the totals, counts the step if any was set, and
// clears the guard for the next step. One invocation.
@compute @workgroup_size(1)
fn tally_guard() {
    var any = 0u;
    for (var k = 0u; k < G.n; k++) {
        let f = atomicExchange(&guard[k], 0u);
        totals[k] += f;
        any = any | f;
    }
    totals[G.n] += any;
}
