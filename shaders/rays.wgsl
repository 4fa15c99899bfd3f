// Ray batches and ray samples.
//
// generate: one ray per request (camera index, pixel index j * W + i) in the Blender
//   convention with the +0.5 pixel-centre offset; slab test against the box gives
//   t_min/t_max clamped to [near, far] (a zero direction component is replaced by 1e-6);
//   a per-ray jitter u in [0, 1) comes from a hash of (seed, ray) when jitter is on, where
//   ray counts from the first ray of the whole request list (ray_offset + r), so a list
//   sampled in parts gets the jitter it gets in one piece.
// flag_samples: candidate k of ray r sits at t = t_min + step_dist * (k + u) / |d|; it
//   survives when its point lies inside the box and, with a mask, in an occupied voxel
//   (nearest-voxel lookup; outside the mask's box counts as empty). With a window
//   (step_offset > 0 or step_limit < steps_per_ray: the renderer marches rays in windows of
//   steps) candidate k is step step_offset + k, and steps from step_limit on do not exist.
// gather_samples: for each surviving candidate (after compaction) writes its ray id, step,
//   position and distance from the ray origin.
// ray_segments: start/end of each ray's run of samples in the compacted order (the
//   compaction keeps candidates ordered by ray, then step).
#import common
#import occupancy

const WG: u32 = 64u;

struct Params {
    box_min: vec3<f32>,
    n_rays: u32,
    box_max: vec3<f32>,
    steps_per_ray: u32,
    mask_min: vec3<f32>,
    use_mask: u32,
    mask_max: vec3<f32>,
    seed: u32,
    mask_res: vec3<u32>,
    jitter: u32,
    near: f32,
    far: f32,
    step_dist: f32,     // stepsize * voxel size, world units between samples
    n_samples: u32,     // gather/segments: compacted sample count
    ray_offset: u32,    // index of request 0 in the whole list (for the jitter hash)
    step_offset: u32,   // flag/gather: candidate k of a ray is its step step_offset + k ...
    step_limit: u32,    // ... and only steps below step_limit exist (a window of the ray)
    _pad0: u32,
}

// Camera k: rows 0..2 of camera-to-world as vec4 (rotation | origin), then (focal, width,
// height, table). table = 0: an ideal pinhole at the image centre; else 1 + the index of the
// camera's lens direction table in this buffer: per pixel, two to a vec4, the camera-space
// x, y (z = -1) of its ray, undistorted on the host (kernels/rays.rs `camera_records`), or
// NO_RAY where the lens has none.
const NO_RAY_ABOVE: f32 = 1e37;
struct Ray {
    origin: vec3<f32>,
    t_min: f32,
    dir: vec3<f32>,
    t_max: f32,
    jitter: f32,
    _pad0: f32,
    _pad1: f32,
    _pad2: f32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> cameras: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> requests: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read_write> rays_out: array<Ray>;
@group(0) @binding(4) var<storage, read> rays: array<Ray>;
@group(0) @binding(5) var<storage, read> mask: array<u32>;
@group(0) @binding(6) var<storage, read_write> flags: array<u32>;
@group(0) @binding(7) var<storage, read> survivors: array<u32>;
@group(0) @binding(8) var<storage, read_write> sample_ray: array<u32>;
@group(0) @binding(9) var<storage, read_write> sample_geom: array<vec4<f32>>;  // xyz, distance
@group(0) @binding(10) var<storage, read> sample_ray_in: array<u32>;
@group(0) @binding(11) var<storage, read_write> segments: array<vec2<u32>>;     // [start, end)

fn hash(x: u32) -> u32 {
    // PCG-style integer hash.
    var s = x * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

@compute @workgroup_size(WG)
fn generate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= P.n_rays { return; }
    let req = requests[r];
    let c0 = cameras[4u * req.x];
    let c1 = cameras[4u * req.x + 1u];
    let c2 = cameras[4u * req.x + 2u];
    let intr = cameras[4u * req.x + 3u];
    let width = u32(intr.y);
    let i = f32(req.y % width);
    let j = f32(req.y / width);
    var d_cam = vec3<f32>((i + 0.5 - 0.5 * intr.y) / intr.x, -(j + 0.5 - 0.5 * intr.z) / intr.x, -1.0);
    var has_ray = true;
    let table = u32(intr.w);
    if table != 0u {
        let pair = cameras[table - 1u + req.y / 2u];
        let xy = select(pair.xy, pair.zw, (req.y & 1u) == 1u);
        has_ray = abs(xy.x) < NO_RAY_ABOVE;
        d_cam = select(vec3<f32>(0.0, 0.0, -1.0), vec3<f32>(xy, -1.0), has_ray);
    }
    let dir = vec3<f32>(dot(c0.xyz, d_cam), dot(c1.xyz, d_cam), dot(c2.xyz, d_cam));
    let origin = vec3<f32>(c0.w, c1.w, c2.w);
    let v = select(dir, vec3<f32>(1e-6), dir == vec3<f32>(0.0));
    let ra = (P.box_max - origin) / v;
    let rb = (P.box_min - origin) / v;
    let lo = min(ra, rb);
    let hi = max(ra, rb);
    var ray: Ray;
    ray.origin = origin;
    ray.dir = dir;
    ray.t_min = clamp(max(max(lo.x, lo.y), lo.z), P.near, P.far);
    ray.t_max = select(ray.t_min, clamp(min(min(hi.x, hi.y), hi.z), P.near, P.far), has_ray);
    ray.jitter = 0.0;
    if P.jitter != 0u {
        ray.jitter = f32(hash(hash(P.seed) ^ (P.ray_offset + r)) >> 8u) * (1.0 / 16777216.0);
    }
    rays_out[r] = ray;
}

fn sample_t(ray: Ray, k: u32) -> f32 {
    return ray.t_min + P.step_dist * (f32(k) + ray.jitter) / length(ray.dir);
}

@compute @workgroup_size(WG)
fn flag_samples(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = linear_index(gid, nwg, WG);
    if c >= P.n_rays * P.steps_per_ray { return; }
    let ray = rays[c / P.steps_per_ray];
    let step = P.step_offset + c % P.steps_per_ray;
    let p = ray.origin + ray.dir * sample_t(ray, step);
    var keep = step < P.step_limit && ray.t_max > ray.t_min && all(p >= P.box_min) && all(p <= P.box_max);
    if keep && P.use_mask != 0u { keep = occupancy_at(p, P.mask_min, P.mask_max, P.mask_res); }
    flags[c] = select(0u, 1u, keep);
}

@compute @workgroup_size(WG)
fn gather_samples(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n_samples { return; }
    let c = survivors[s];
    let r = c / P.steps_per_ray;
    let ray = rays[r];
    let t = sample_t(ray, P.step_offset + c % P.steps_per_ray);
    sample_ray[s] = r;
    sample_geom[s] = vec4<f32>(ray.origin + ray.dir * t, t * length(ray.dir));
}

@compute @workgroup_size(WG)
fn ray_segments(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n_samples { return; }
    let r = sample_ray_in[s];
    if s == 0u || sample_ray_in[s - 1u] != r { segments[r].x = s; }
    if s + 1u == P.n_samples || sample_ray_in[s + 1u] != r { segments[r].y = s + 1u; }
}
