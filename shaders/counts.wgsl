// Row counts kept on the device (gpu/rows.rs): from a raw count (a compaction's), the
// count clamped to the capacity the consumers' buffers hold, an overflow flag, the raw
// count itself, and one
// indirect-dispatch record per workgroup size of its consumers, split into x and y as
// groups_1d (kernel.rs) splits them, so every consumer's linear_index covers its rows.
struct Params {
    capacity: u32,
    n_sizes: u32,
    _pad0: u32,
    _pad1: u32,
    // Rows per workgroup of each record, four per vec4.
    sizes: array<vec4<u32>, 2>,
}
@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> raw_count: array<u32>;
@group(0) @binding(2) var<storage, read_write> rows: array<u32>;

const HEADER: u32 = 3u;
const MAX_X: u32 = 65535u;

@compute @workgroup_size(1)
fn row_args() {
    let raw = raw_count[0];
    let n = min(raw, P.capacity);
    rows[0] = n;
    rows[1] = select(0u, 1u, raw > P.capacity);
    rows[2] = raw;
    for (var i = 0u; i < P.n_sizes; i++) {
        let per = P.sizes[i / 4u][i % 4u];
        // At least one workgroup, as groups_1d gives (its invocations find no row).
        let groups = max((n + per - 1u) / per, 1u);
        let x = min(groups, MAX_X);
        rows[HEADER + 3u * i] = x;
        rows[HEADER + 3u * i + 1u] = (groups + x - 1u) / x;
        rows[HEADER + 3u * i + 2u] = 1u;
    }
}

// tally[T.slot] += the count of `rows` (a logging step's total over its parts).
struct TallyParams {
    slot: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(3) var<uniform> T: TallyParams;
@group(0) @binding(4) var<storage, read> counted: array<u32>;
@group(0) @binding(5) var<storage, read_write> tally: array<u32>;

@compute @workgroup_size(1)
fn add_count() {
    tally[T.slot] += counted[0];
}
