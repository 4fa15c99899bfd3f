// Fused MLP, forward and backward for adapters with subgroups of at least 8 lanes and
// widths that are multiples of 8. Layout, bindings and slot scheme: mlp_layout.wgsl.
//
// Why this shape: on a software adapter (llvmpipe) every invocation is a SIMD lane, and a
// load whose address depends on a loop counter is done lane by lane, even when every lane
// reads the same word; a loop-carried private value that does not fit the CPU's vector
// registers is spilled and reloaded every iteration. So every matrix product here is one
// pattern (DOT4 below):
// - each invocation holds one vector in named vec4 registers (`#unroll`: constant indices,
//   no per-lane indexing) that it dots with matrix rows;
// - the matrix is read 8 vec4s at a time, one per lane, and handed to every lane with
//   subgroupBroadcast: one lane-by-lane load feeds 8 lanes' worth of weights;
// - four rows at a time, so only four vec4 accumulators live across the unrolled code.
// The forward dots a row's activations with W's rows; the backward dots a row's output
// gradient with the rows of W^T (`transpose_weights`) for the input gradient, and an
// output neuron's gradients over the tile's rows with the tile's input columns for the
// weight gradient. On a GPU the same code is a register-blocked matrix product with
// coalesced loads.
//
// Host constants of this file: ROWS (rows per workgroup, a multiple of 8); IN_V4, HID_V4
// (widths in vec4s); and as full chunks of 8 vec4s then the rest (the unroll counts):
// IN_F8 / IN_T, HID_F8 / HID_T, OUT_F8 / OUT_T (the output width, padded to vec4s) and
// ROW_F8 / ROW_T (ROWS / 4). naga 30 takes the subgroup builtins without an `enable`.
#import mlp_layout

// vec4s per feature column of a tile.
const RV4: u32 = ROWS / 4u;
// Every layer's input for the tile's rows: acts[v * ROWS + s] holds features 4v..4v+3 of
// row s (as in a row's registers, so loading them is one vec4 per register).
var<workgroup> acts: array<vec4<f32>, ACT_V4 * ROWS>;
// d loss / d (one layer's output, then its input), feature-major: feature o of row s is
// grads[o * ROWS + s], so four rows of one feature are four neighbours. A scalar array:
// llvmpipe turns a runtime component index into a vec4 into a load of the whole vec4.
var<workgroup> grads: array<f32, MAXW * ROWS>;
// W^T of every layer (see wt_offset), written by transpose_weights for the backward.
@group(0) @binding(8) var<storage, read_write> params_t: array<vec4<f32>>;

fn act_row4(v: u32, s: u32) -> vec4<f32> { return acts[v * ROWS + s]; }
fn set_act_row4(v: u32, s: u32, x: vec4<f32>) { acts[v * ROWS + s] = x; }
// Features 4v..4v+3 of row s of grads, and their store.
fn grad_row4(v: u32, s: u32) -> vec4<f32> {
    let i = 4u * v * ROWS + s;
    return vec4<f32>(grads[i], grads[i + ROWS], grads[i + 2u * ROWS], grads[i + 3u * ROWS]);
}
fn set_grad_row4(v: u32, s: u32, g: vec4<f32>) {
    let i = 4u * v * ROWS + s;
    grads[i] = g.x;
    grads[i + ROWS] = g.y;
    grads[i + 2u * ROWS] = g.z;
    grads[i + 3u * ROWS] = g.w;
}
// Rows 4v..4v+3 of grads' feature o.
fn grad_col4(v: u32, o: u32) -> vec4<f32> {
    let i = o * ROWS + 4u * v;
    return vec4<f32>(grads[i], grads[i + 1u], grads[i + 2u], grads[i + 3u]);
}
// The matrices DOT4 reads, by vec4 index i and matrix row r mod 4: W, W^T, and the
// columns of acts: feature 4v + r of tile rows 4q..4q+3 for i = v * ROWS / 4 + q (r is
// a constant there, so no runtime component index).
fn w4(i: u32, r: u32) -> vec4<f32> { return params[i]; }
fn wt4(i: u32, r: u32) -> vec4<f32> { return params_t[i]; }
fn act_col4(i: u32, r: u32) -> vec4<f32> {
    let a = (i / RV4) * ROWS + 4u * (i % RV4);
    return vec4<f32>(acts[a][r], acts[a + 1u][r], acts[a + 2u][r], acts[a + 3u][r]);
}

// W^T of layer l starts at vec4 wt_offset(l): layer_in(l) rows of ceil(layer_out(l) / 4)
// vec4s, zero past layer_out(l). Every layer but the last has HIDDEN outputs.
fn wt_offset(l: u32) -> u32 {
    if l == 0u { return 0u; }
    return IN_DIM * HIDDEN / 4u + (l - 1u) * HIDDEN * HIDDEN / 4u;
}
const WT_V4: u32 = IN_DIM * HIDDEN / 4u + (N_LAYERS - 2u) * HIDDEN * HIDDEN / 4u + HIDDEN * OUT_V4;

// REG_c_k (c < F8, k < 8) and REG_t_k (k < T) = FN(BASE + their index, ARG): one vector of
// 8 F8 + T vec4s in named registers.
#macro LOAD REG FN BASE ARG F8 T
#unroll c $F8
#unroll k 8
    let $REG_$c_$k = $FN($BASE + 8u * $cu + $ku, $ARG);
#endunroll
#endunroll
#unroll k $T
    let $REG_t_$k = $FN($BASE + 8u * $F8 + $ku, $ARG);
#endunroll
#endmacro

// s = vec4(dot(SRC(at_r ..), REG) for r < 4): the vector REG (see LOAD) against four rows
// of a vec4 matrix, which start at at_0..at_3 and are read through SRC(vec4 index, r).
// Lane k of each 8 loads the k-th vec4 of a chunk; subgroupBroadcast hands it to all.
#macro DOT4 SRC REG F8 T
#unroll r 4
    var acc_$r = vec4<f32>(0.0);
#unroll c $F8
    {
        let w = $SRC(at_$r + 8u * $cu + lane8, $ru);
#unroll k 8
        acc_$r = fma(subgroupBroadcast(w, $ku), $REG_$c_$k, acc_$r);
#endunroll
    }
#endunroll
    if $T > 0u {
        let w = $SRC(at_$r + 8u * $F8 + lane8 % max($T, 1u), $ru);
#unroll k $T
        acc_$r = fma(subgroupBroadcast(w, $ku), $REG_t_$k, acc_$r);
#endunroll
    }
#endunroll
    let s = vec4<f32>(hsum(acc_0), hsum(acc_1), hsum(acc_2), hsum(acc_3));
#endmacro

// Layer l's forward for an input width of NV = 8 F8 + T vec4s. Hidden layers write
// ReLU(W x + b) to the next layer's acts; the output layer writes W x + b to `output`.
#macro DENSE NAME F8 T NV
fn dense_$NAME(l: u32, lid: u32, lane8: u32, row: u32, valid: bool) {
    let src = act_offset(l);
#expand LOAD x act_row4 src lid $F8 $T
    let w0 = weight_offset(l) / 4u;
    let nout = layer_out(l);
    let last = l + 1u == N_LAYERS;
    let obase = row * P.out_stride + P.out_offset;
    for (var o4 = 0u; 4u * o4 < nout; o4++) {
#unroll r 4
        // Rows past the output layer's width repeat its last row (and are not stored).
        let at_$r = w0 + min(4u * o4 + $ru, nout - 1u) * $NV;
#endunroll
#expand DOT4 w4 x $F8 $T
        let b = bias_offset(l) + 4u * o4;
        if last {
            if valid {
                for (var j = 0u; j < 4u && 4u * o4 + j < nout; j++) { output[obase + 4u * o4 + j] = s[j] + param(b + j); }
            }
        } else {
            set_act_row4(act_offset(l + 1u) + o4, lid, max(s + params[b / 4u], vec4<f32>(0.0)));
        }
    }
}
#endmacro
#expand DENSE first IN_F8 IN_T IN_V4
#expand DENSE hidden HID_F8 HID_T HID_V4

// Layer l's backward, for an input width of NV = 8 F8 + T vec4s and an output width of
// ONV = 8 OF8 + OT vec4s, given grads of its output for every row of the tile: adds its
// weight and bias gradients into this workgroup's slot, then replaces grads with the
// gradient of its input (through the ReLU that produced it). Layer 0 writes its input
// gradient to grad_input instead, when asked for.
#macro BACKPROP NAME F8 T NV OF8 OT ONV
fn backprop_$NAME(l: u32, lid: u32, lane8: u32, slot_base: u32, row: u32, valid: bool) {
    let nout = layer_out(l);
    let src = act_offset(l);
    let w0 = weight_offset(l) / 4u;
    // This row's output gradient, for the input gradient below.
#expand LOAD g grad_row4 0u lid $OF8 $OT
    // Weight gradient dW[o][i] = sum over the tile's rows s of g[s][o] x[s][i]: invocation
    // o holds g[.][o] in registers and dots it with the input columns, four at a time.
    for (var b = 0u; b < nout; b += ROWS) {
        let o = b + lid;
        let og = min(o, nout - 1u);
#expand LOAD gc grad_col4 0u og ROW_F8 ROW_T
        for (var i4 = 0u; i4 < $NV; i4++) {
#unroll r 4
            let at_$r = (src + i4) * RV4;
#endunroll
#expand DOT4 act_col4 gc ROW_F8 ROW_T
            if o < nout { slots[slot_base + w0 + o * $NV + i4] += s; }
        }
        var bias_acc = vec4<f32>(0.0);
        for (var v = 0u; v < RV4; v++) { bias_acc += grad_col4(v, og); }
        if o < nout {
            let bo = bias_offset(l) + o;
            slots[slot_base + bo / 4u][bo % 4u] += hsum(bias_acc);
        }
    }
    // Every row's output gradients have been read: replace them with input gradients.
    workgroupBarrier();
    if l > 0u || P.want_input_grad != 0u {
        let t0 = wt_offset(l);
        let ib = row * P.in_stride + P.in_offset;
        for (var i4 = 0u; i4 < $NV; i4++) {
#unroll r 4
            let at_$r = t0 + (4u * i4 + $ru) * $ONV;
#endunroll
#expand DOT4 wt4 g $OF8 $OT
            if l > 0u {
                set_grad_row4(i4, lid, relu_mask(s, act_row4(src + i4, lid)));
            } else if valid {
                store_row4(ib + 4u * i4, s);
            }
        }
    }
}
#endmacro
#expand BACKPROP first IN_F8 IN_T IN_V4 HID_F8 HID_T HID_V4
#expand BACKPROP hidden HID_F8 HID_T HID_V4 HID_F8 HID_T HID_V4
#expand BACKPROP last HID_F8 HID_T HID_V4 OUT_F8 OUT_T OUT_V4

fn relu_mask(g: vec4<f32>, a: vec4<f32>) -> vec4<f32> { return select(vec4<f32>(0.0), g, a > vec4<f32>(0.0)); }
fn store_row4(base: u32, g: vec4<f32>) {
    grad_input[base] = g.x;
    grad_input[base + 1u] = g.y;
    grad_input[base + 2u] = g.z;
    grad_input[base + 3u] = g.w;
}

// Loads this invocation's input row into acts (zeros past the last row).
fn load_input(row: u32, valid: bool, lid: u32) {
    let base = row * P.in_stride + P.in_offset;
    for (var i = 0u; i < IN_V4; i++) {
        var v = vec4<f32>(0.0);
        if valid {
            let b = base + 4u * i;
            v = vec4<f32>(input[b], input[b + 1u], input[b + 2u], input[b + 3u]);
        }
        set_act_row4(i, lid, v);
    }
}

// Forward of this invocation's row through every layer but the last, into acts.
fn recompute_hidden(row: u32, valid: bool, lid: u32, lane8: u32) {
    load_input(row, valid, lid);
    dense_first(0u, lid, lane8, row, valid);
    for (var l = 1u; l + 1u < N_LAYERS; l++) { dense_hidden(l, lid, lane8, row, valid); }
}

@compute @workgroup_size(ROWS)
fn forward_subgroups(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let row = (wid.x + wid.y * nwg.x) * ROWS + lid;
    let valid = row < P.n_rows;
    recompute_hidden(row, valid, lid, lane % 8u);
    dense_hidden(N_LAYERS - 1u, lid, lane % 8u, row, valid);
}

// params_t = W^T of every layer (see wt_offset), one vec4 per invocation.
@compute @workgroup_size(64)
fn transpose_weights(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    if e >= WT_V4 { return; }
    var l = 0u;
    while l + 1u < N_LAYERS && e >= wt_offset(l + 1u) { l++; }
    let nin = layer_in(l);
    let nout = layer_out(l);
    let onv = (nout + 3u) / 4u;
    let i = (e - wt_offset(l)) / onv;
    let o4 = (e - wt_offset(l)) % onv;
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) {
        let o = 4u * o4 + j;
        if o < nout { v[j] = param(weight_offset(l) + o * nin + i); }
    }
    params_t[e] = v;
}

@compute @workgroup_size(ROWS)
fn backward_subgroups(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let slot = wid.x + wid.y * nwg.x;
    let n_groups = nwg.x * nwg.y;
    let n_tiles = (P.n_rows + ROWS - 1u) / ROWS;
    let slot_base = slot * P.n_params_v4;
    let lane8 = lane % 8u;
    for (var tile = slot; tile < n_tiles; tile += n_groups) {
        let row = tile * ROWS + lid;
        let valid = row < P.n_rows;
        // The previous tile's last readers of acts and grads are done.
        workgroupBarrier();
        recompute_hidden(row, valid, lid, lane8);
        let gbase = row * P.out_stride + P.out_offset;
        for (var o4 = 0u; o4 < OUT_V4; o4++) {
            var g = vec4<f32>(0.0);
            for (var j = 0u; j < 4u; j++) {
                if valid && 4u * o4 + j < OUT_DIM { g[j] = grad_output[gbase + 4u * o4 + j]; }
            }
            set_grad_row4(o4, lid, g);
        }
        workgroupBarrier();
        backprop_last(N_LAYERS - 1u, lid, lane8, slot_base, row, valid);
        for (var l = N_LAYERS - 2u; l > 0u; l--) {
            workgroupBarrier();
            backprop_hidden(l, lid, lane8, slot_base, row, valid);
        }
        workgroupBarrier();
        backprop_first(0u, lid, lane8, slot_base, row, valid);
    }
}
