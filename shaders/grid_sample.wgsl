// Trilinear interpolation of a dense voxel grid at points, forward and backward.
//
// The grid covers the box [xyz_min, xyz_max] with corners aligned: xyz_min is voxel 0 and
// xyz_max is voxel res-1 (PyTorch's grid_sample with align_corners=True, zero padding: a
// corner outside the grid contributes nothing). A grid larger than one storage binding is
// split into chunks of whole channels; one dispatch handles one chunk, writing channels
// [first_channel, first_channel + channels) of each output row. Within a chunk a voxel's
// channels are contiguous, voxels z fastest: index ((x * ny + y) * nz + z) * channels + c,
// so one corner's channels come in one cache line (with CHANNEL_VEC4, where the chunk's
// channels are a multiple of 4, as vec4 loads).
#import common

const WG: u32 = 64u;

struct Params {
    res: vec3<u32>,
    n_points: u32,
    xyz_min: vec3<f32>,
    channels: u32,        // channels in this chunk
    xyz_max: vec3<f32>,
    row_stride: u32,      // floats per output row (>= all channels)
    first_channel: u32,   // column of this chunk's first channel in an output row
    point_grad: u32,      // backward: 1 to accumulate d/dpoint
    point_stride: u32,    // floats per point row (xyz first)
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
#ifdef CHANNEL_VEC4
@group(0) @binding(1) var<storage, read> grid: array<vec4<f32>>;
// Channels c0..c0+3 of voxel v (c0 a multiple of 4).
fn corner4(v: u32, c0: u32) -> vec4<f32> {
    return grid[(v * P.channels + c0) >> 2u];
}
#else
@group(0) @binding(1) var<storage, read> grid: array<f32>;
// Channels c0..c0+3 of voxel v, zero past the chunk's last channel.
fn corner4(v: u32, c0: u32) -> vec4<f32> {
    let b = v * P.channels + c0;
    let left = P.channels - c0;
    var r = vec4<f32>(grid[b], 0.0, 0.0, 0.0);
    if left > 1u { r.y = grid[b + 1u]; }
    if left > 2u { r.z = grid[b + 2u]; }
    if left > 3u { r.w = grid[b + 3u]; }
    return r;
}
#endif
@group(0) @binding(2) var<storage, read> points: array<f32>;     // [n][point_stride], xyz first
@group(0) @binding(3) var<storage, read_write> values: array<f32>; // forward out: [n][row_stride]
@group(0) @binding(4) var<storage, read> grad_values: array<f32>;  // backward in: [n][row_stride]
@group(0) @binding(6) var<storage, read_write> grad_points: array<f32>; // [n][3], accumulated

#ifdef NATIVE_F32_ATOMIC
@group(0) @binding(5) var<storage, read_write> grad_grid: array<atomic<f32>>;
fn grad_grid_add(i: u32, v: f32) {
    atomicAdd(&grad_grid[i], v);
}
#else
@group(0) @binding(5) var<storage, read_write> grad_grid: array<atomic<u32>>;
fn grad_grid_add(i: u32, v: f32) {
    // Compare-exchange emulation for adapters without float atomics.
    var old = atomicLoad(&grad_grid[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grad_grid[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged { break; }
        old = r.old_value;
    }
}
#endif

// The 8 corners of the cell holding a point: voxel index and weight,
// with weight 0 for corners outside the grid. Also the weight derivatives per axis.
struct Cell {
    index: array<u32, 8>,
    weight: array<f32, 8>,
    dweight: array<vec3<f32>, 8>,
    scale: vec3<f32>,   // d(voxel coordinate)/d(world coordinate)
}

fn cell_of(p: vec3<f32>) -> Cell {
    var cell: Cell;
    let extent = vec3<f32>(P.res - vec3<u32>(1u));
    cell.scale = extent / (P.xyz_max - P.xyz_min);
    let finite = is_finite3(p);
    // Clamp far-away points before the float->int conversion; they get zero weight anyway.
    let u = clamp((p - P.xyz_min) * cell.scale, vec3<f32>(-2.0), extent + vec3<f32>(2.0));
    let f = floor(u);
    let t = u - f;
    let i0 = vec3<i32>(f);
    let res = vec3<i32>(P.res);
    for (var k = 0u; k < 8u; k++) {
        let o = vec3<u32>(k & 1u, (k >> 1u) & 1u, (k >> 2u) & 1u);
        let c = i0 + vec3<i32>(o);
        let w = select(vec3<f32>(1.0) - t, t, o == vec3<u32>(1u));
        let dw = select(vec3<f32>(-1.0), vec3<f32>(1.0), o == vec3<u32>(1u));
        let inside = finite && all(c >= vec3<i32>(0)) && all(c < res);
        let cu = vec3<u32>(max(c, vec3<i32>(0)));
        cell.index[k] = (cu.x * P.res.y + cu.y) * P.res.z + cu.z;
        cell.weight[k] = select(0.0, w.x * w.y * w.z, inside);
        cell.dweight[k] = select(vec3<f32>(0.0), dw * vec3<f32>(w.y * w.z, w.x * w.z, w.x * w.y), inside);
    }
    return cell;
}

fn load_point(n: u32) -> vec3<f32> {
    let b = n * P.point_stride;
    return vec3<f32>(points[b], points[b + 1u], points[b + 2u]);
}

// The gradient of channels c0..c0+3 of point n's row, zero past the chunk's last.
fn load_grad4(n: u32, c0: u32) -> vec4<f32> {
    let b = n * P.row_stride + P.first_channel + c0;
    var g = vec4<f32>(0.0);
    for (var j = 0u; j < min(4u, P.channels - c0); j++) { g[j] = grad_values[b + j]; }
    return g;
}

// forward and backward come in two builds: with CHANNEL_VEC4, four channels per load;
// without, one channel at a time, as before the channels were contiguous (on llvmpipe a
// guarded vec4 costs a 1-channel density grid 2.5x).
@compute @workgroup_size(WG)
fn forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_index(gid, nwg, WG);
    if n >= P.n_points { return; }
    let cell = cell_of(load_point(n));
    let row = n * P.row_stride + P.first_channel;
#ifdef CHANNEL_VEC4
    for (var c0 = 0u; c0 < P.channels; c0 += 4u) {
        var acc = vec4<f32>(0.0);
        for (var k = 0u; k < 8u; k++) {
            if cell.weight[k] != 0.0 {
                acc += cell.weight[k] * corner4(cell.index[k], c0);
            }
        }
        values[row + c0] = acc.x;
        values[row + c0 + 1u] = acc.y;
        values[row + c0 + 2u] = acc.z;
        values[row + c0 + 3u] = acc.w;
    }
#else
    for (var c = 0u; c < P.channels; c++) {
        var acc = 0.0;
        for (var k = 0u; k < 8u; k++) {
            if cell.weight[k] != 0.0 {
                acc += cell.weight[k] * grid[cell.index[k] * P.channels + c];
            }
        }
        values[row + c] = acc;
    }
#endif
}

// Scatter-adds w * grad into the grid gradient; with point_grad, also adds
// sum_c grad_c * d(value_c)/d(point) to grad_points (one invocation per point, so no race).
@compute @workgroup_size(WG)
fn backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_index(gid, nwg, WG);
    if n >= P.n_points { return; }
    let cell = cell_of(load_point(n));
    let row = n * P.row_stride + P.first_channel;
    var dp = vec3<f32>(0.0);
#ifdef CHANNEL_VEC4
    for (var c0 = 0u; c0 < P.channels; c0 += 4u) {
        let g = vec4<f32>(grad_values[row + c0], grad_values[row + c0 + 1u], grad_values[row + c0 + 2u], grad_values[row + c0 + 3u]);
        if all(g == vec4<f32>(0.0)) { continue; }
        for (var k = 0u; k < 8u; k++) {
            if cell.weight[k] != 0.0 {
                let base = cell.index[k] * P.channels + c0;
                for (var j = 0u; j < 4u; j++) {
                    if g[j] != 0.0 { grad_grid_add(base + j, cell.weight[k] * g[j]); }
                }
            }
            if P.point_grad != 0u && any(cell.dweight[k] != vec3<f32>(0.0)) {
                dp += cell.dweight[k] * dot(g, corner4(cell.index[k], c0));
            }
        }
    }
#else
    for (var c = 0u; c < P.channels; c++) {
        let g = grad_values[row + c];
        if g == 0.0 { continue; }
        for (var k = 0u; k < 8u; k++) {
            let i = cell.index[k] * P.channels + c;
            if cell.weight[k] != 0.0 {
                grad_grid_add(i, cell.weight[k] * g);
            }
            if P.point_grad != 0u && any(cell.dweight[k] != vec3<f32>(0.0)) {
                dp += cell.dweight[k] * (g * grid[i]);
            }
        }
    }
#endif
    if P.point_grad != 0u {
        dp *= cell.scale;
        grad_points[3u * n] += dp.x;
        grad_points[3u * n + 1u] += dp.y;
        grad_points[3u * n + 2u] += dp.z;
    }
}

// The cell a point falls in, as one number (its lowest corner, offset so the clamped range
// [-2, res + 1] stays non-negative); NO_CELL for a point with no corner inside the grid.
const NO_CELL: u32 = 0xffffffffu;
fn cell_key(p: vec3<f32>, cell: Cell) -> u32 {
    var any_inside = false;
    for (var k = 0u; k < 8u; k++) { any_inside = any_inside || cell.weight[k] != 0.0; }
    if !any_inside { return NO_CELL; }
    let extent = vec3<f32>(P.res - vec3<u32>(1u));
    let u = clamp((p - P.xyz_min) * cell.scale, vec3<f32>(-2.0), extent + vec3<f32>(2.0));
    let c = vec3<u32>(vec3<i32>(floor(u)) + vec3<i32>(2));
    let span = P.res + vec3<u32>(4u);
    return (c.x * span.y + c.y) * span.z + c.z;
}

// Each point's cell, and its 8 corner shares of four channels' gradient, for merging.
var<workgroup> keys: array<u32, WG>;
var<workgroup> shares: array<vec4<f32>, 8u * WG>;

// The backward for GPUs, with the same results as `backward` up to float rounding. Samples
// along a ray come in order, so neighbouring invocations often share a cell: the first of
// each run of equal cells in the workgroup adds the run's summed shares, one atomic per
// corner and channel for the run, where float atomics on one voxel would serialise. (On
// llvmpipe the barriers and the run loops cost more than the atomics saved: 1.4x slower.)
@compute @workgroup_size(WG)
fn backward_merged(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) lid: u32,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_index(gid, nwg, WG);
    let valid = n < P.n_points;
    var p = vec3<f32>(0.0);
    if valid { p = load_point(n); }
    let cell = cell_of(p);
    let key = select(NO_CELL, cell_key(p, cell), valid);
    keys[lid] = key;
    var dp = vec3<f32>(0.0);
    for (var c0 = 0u; c0 < P.channels; c0 += 4u) {
        var g = vec4<f32>(0.0);
        if key != NO_CELL { g = load_grad4(n, c0); }
        // The previous channels' shares are added (and keys written, the first time).
        workgroupBarrier();
        for (var k = 0u; k < 8u; k++) { shares[lid * 8u + k] = cell.weight[k] * g; }
        workgroupBarrier();
        if key != NO_CELL && (lid == 0u || keys[lid - 1u] != key) {
            var run_end = lid + 1u;
            while run_end < WG && keys[run_end] == key { run_end++; }
            for (var k = 0u; k < 8u; k++) {
                var s = shares[lid * 8u + k];
                for (var m = lid + 1u; m < run_end; m++) { s += shares[m * 8u + k]; }
                let base = cell.index[k] * P.channels + c0;
                for (var j = 0u; j < min(4u, P.channels - c0); j++) {
                    if s[j] != 0.0 { grad_grid_add(base + j, s[j]); }
                }
            }
        }
        if P.point_grad != 0u && key != NO_CELL && any(g != vec4<f32>(0.0)) {
            for (var k = 0u; k < 8u; k++) {
                if any(cell.dweight[k] != vec3<f32>(0.0)) {
                    dp += cell.dweight[k] * dot(g, corner4(cell.index[k], c0));
                }
            }
        }
    }
    if P.point_grad != 0u && valid {
        dp *= cell.scale;
        grad_points[3u * n] += dp.x;
        grad_points[3u * n + 1u] += dp.y;
        grad_points[3u * n + 2u] += dp.z;
    }
}
