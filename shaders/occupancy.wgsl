// Nearest-voxel lookup in a binary occupancy grid (one u32 per voxel, z fastest) spanning
// [lo, hi] with corners aligned; points outside the grid count as empty. The importing
// shader declares the grid as `mask: array<u32>`.
fn occupancy_at(p: vec3<f32>, lo: vec3<f32>, hi: vec3<f32>, res: vec3<u32>) -> bool {
    let u = (p - lo) / (hi - lo) * vec3<f32>(res - vec3<u32>(1u));
    let v = vec3<i32>(round(clamp(u, vec3<f32>(-1.0), vec3<f32>(res))));
    if any(v < vec3<i32>(0)) || any(v >= vec3<i32>(res)) { return false; }
    let vu = vec3<u32>(v);
    return mask[(vu.x * res.y + vu.y) * res.z + vu.z] != 0u;
}
