// Shared helpers. Every 1-D kernel is dispatched as a 2-D grid of workgroups (a dimension
// holds at most 65,535), so the linear item index folds the y dimension back in.
fn linear_index(gid: vec3<u32>, nwg: vec3<u32>, wg_size: u32) -> u32 {
    return gid.x + gid.y * nwg.x * wg_size;
}

fn is_finite3(p: vec3<f32>) -> bool {
    // NaN fails every comparison; infinities fail the magnitude test.
    return all(abs(p) <= vec3<f32>(3.0e38));
}
