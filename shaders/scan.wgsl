// Exclusive prefix sum of u32 values and stream compaction.
//
// scan_blocks: each workgroup scans BLOCK = WG * ITEMS consecutive values (sequentially
// within an invocation, then a Hillis-Steele scan of the invocation totals) and writes the
// block's total to block_sums. The host scans block_sums recursively and add_block_offsets
// adds them back. compact then writes, for every i whose flag is non-zero, i to
// indices[prefix[i] + block_offsets[i / BLOCK]] (the offsets are added there, not by a pass
// of their own), and the total count to count[0].
//
// Host constant ITEMS: values per invocation. Many per invocation keep the number of
// workgroups, and so of the scan's barrier rounds, small (on llvmpipe a barrier switches
// every fibre of the workgroup); the sequential part costs the same at any ITEMS.
#import common

const WG: u32 = 256u;
const BLOCK: u32 = WG * ITEMS;

struct Params {
    n: u32,
    binarize: u32,      // scan (value != 0) instead of the values
    has_offsets: u32,   // compact: flag_prefix is per block, block_offsets completes it
    _pad: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> values: array<u32>;
@group(0) @binding(2) var<storage, read_write> prefix: array<u32>;
@group(0) @binding(3) var<storage, read_write> block_sums: array<u32>;
@group(0) @binding(4) var<storage, read> block_offsets: array<u32>;
@group(0) @binding(5) var<storage, read> flags: array<u32>;
@group(0) @binding(6) var<storage, read> flag_prefix: array<u32>;
@group(0) @binding(7) var<storage, read_write> indices: array<u32>;
@group(0) @binding(8) var<storage, read_write> count: array<u32>;

var<workgroup> totals: array<u32, WG>;

@compute @workgroup_size(WG)
fn scan_blocks(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.x + wid.y * nwg.x;
    let base = block * BLOCK + lid * ITEMS;
    var local: array<u32, ITEMS>;
    var sum = 0u;
    for (var k = 0u; k < ITEMS; k++) {
        local[k] = sum;
        if base + k < P.n {
            let v = values[base + k];
            sum += select(v, min(v, 1u), P.binarize != 0u);
        }
    }
    totals[lid] = sum;
    workgroupBarrier();
    for (var offset = 1u; offset < WG; offset <<= 1u) {
        var add = 0u;
        if lid >= offset { add = totals[lid - offset]; }
        workgroupBarrier();
        totals[lid] += add;
        workgroupBarrier();
    }
    // totals[lid] is now the inclusive sum up to this invocation.
    let before = totals[lid] - sum;
    for (var k = 0u; k < ITEMS; k++) {
        if base + k < P.n { prefix[base + k] = before + local[k]; }
    }
    if lid == WG - 1u { block_sums[block] = totals[lid]; }
}

@compute @workgroup_size(WG)
fn add_block_offsets(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= P.n { return; }
    prefix[i] += block_offsets[i / BLOCK];
}

@compute @workgroup_size(WG)
fn compact(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= P.n { return; }
    var at = flag_prefix[i];
    if P.has_offsets != 0u { at += block_offsets[i / BLOCK]; }
    if flags[i] != 0u { indices[at] = i; }
    if i + 1u == P.n { count[0] = at + select(0u, 1u, flags[i] != 0u); }
}
