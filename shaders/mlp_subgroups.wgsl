// Fused MLP, forward and backward for adapters with subgroups of at least 8 lanes and
// widths that are multiples of 8. Layout, bindings and slot scheme: mlp_layout.wgsl.
//
// Why this shape: on a software adapter (llvmpipe) every invocation is a SIMD lane, and a
// load whose address depends on a loop counter is done lane by lane, even when every lane
// reads the same word. So
// - each invocation keeps the layer input of its row in named vec4 registers (`#unroll`:
//   constant indices, no per-lane indexing);
// - weights are read 8 vec4s at a time, one per lane, and handed to every lane with
//   subgroupBroadcast: one lane-by-lane load feeds 8 lanes' worth of weights.
// On a GPU the same code is a register-blocked matrix product with coalesced weight loads.
//
// Host constants of this file: ROWS (rows per workgroup, a multiple of 8), IN_V4 and HID_V4
// (widths in vec4s), IN_F8 / IN_T and HID_F8 / HID_T (a width as full chunks of 8 vec4s,
// then the rest). naga 30 takes the subgroup builtins without an `enable` directive.
#import mlp_layout

// Every layer's input, per row of the workgroup: acts[(act_offset(l) + v) * ROWS + row].
var<workgroup> acts: array<vec4<f32>, ACT_V4 * ROWS>;
// d loss / d (a layer's output), per row: grads[o * ROWS + row].
var<workgroup> grads: array<f32, MAXW * ROWS>;

// Loads this invocation's input row into acts (zeros past the last row).
fn load_input(row: u32, valid: bool, lid: u32) {
    let base = row * P.in_stride + P.in_offset;
    for (var i = 0u; i < IN_V4; i++) {
        var v = vec4<f32>(0.0);
        if valid {
            let b = base + 4u * i;
            v = vec4<f32>(input[b], input[b + 1u], input[b + 2u], input[b + 3u]);
        }
        acts[i * ROWS + lid] = v;
    }
}

// Layer 0 (input width IN_DIM): acts of layer 1 = ReLU(W x + b).
fn dense_first(lid: u32, lane8: u32) {
#unroll c IN_F8
#unroll k 8
    let x_$c_$k = acts[(8u * $cu + $ku) * ROWS + lid];
#endunroll
#endunroll
#unroll k IN_T
    let x_t_$k = acts[(8u * IN_F8 + $ku) * ROWS + lid];
#endunroll
    let b4 = bias_offset(0u) / 4u;
    let dst = act_offset(1u);
    for (var o4 = 0u; o4 < HID_V4; o4++) {
#unroll r 4
        var acc_$r = vec4<f32>(0.0);
        let wrow_$r = (4u * o4 + $ru) * IN_V4;
#unroll c IN_F8
        {
            let w = params[wrow_$r + 8u * $cu + lane8];
#unroll k 8
            acc_$r = fma(subgroupBroadcast(w, $ku), x_$c_$k, acc_$r);
#endunroll
        }
#endunroll
        {
            let w = params[wrow_$r + 8u * IN_F8 + lane8 % max(IN_T, 1u)];
#unroll k IN_T
            acc_$r = fma(subgroupBroadcast(w, $ku), x_t_$k, acc_$r);
#endunroll
        }
#endunroll
        let s = vec4<f32>(hsum(acc_0), hsum(acc_1), hsum(acc_2), hsum(acc_3)) + params[b4 + o4];
        acts[(dst + o4) * ROWS + lid] = max(s, vec4<f32>(0.0));
    }
}

// Layer l >= 1 (input width HIDDEN). Hidden layers write ReLU(W x + b) to acts of layer
// l + 1; the output layer writes W x + b to `output` (only the forward calls it for that).
fn dense_hidden(l: u32, lid: u32, lane8: u32, row: u32, valid: bool) {
    let src = act_offset(l);
#unroll c HID_F8
#unroll k 8
    let x_$c_$k = acts[(src + 8u * $cu + $ku) * ROWS + lid];
#endunroll
#endunroll
#unroll k HID_T
    let x_t_$k = acts[(src + 8u * HID_F8 + $ku) * ROWS + lid];
#endunroll
    let w0 = weight_offset(l) / 4u;
    let nout = layer_out(l);
    let last = l + 1u == N_LAYERS;
    let obase = row * P.out_stride + P.out_offset;
    for (var o4 = 0u; 4u * o4 < nout; o4++) {
#unroll r 4
        var acc_$r = vec4<f32>(0.0);
        // Rows past the output layer's width repeat its last row (and are not stored).
        let wrow_$r = w0 + min(4u * o4 + $ru, nout - 1u) * HID_V4;
#unroll c HID_F8
        {
            let w = params[wrow_$r + 8u * $cu + lane8];
#unroll k 8
            acc_$r = fma(subgroupBroadcast(w, $ku), x_$c_$k, acc_$r);
#endunroll
        }
#endunroll
        {
            let w = params[wrow_$r + 8u * HID_F8 + lane8 % max(HID_T, 1u)];
#unroll k HID_T
            acc_$r = fma(subgroupBroadcast(w, $ku), x_t_$k, acc_$r);
#endunroll
        }
#endunroll
        let b = bias_offset(l) + 4u * o4;
        let s = vec4<f32>(hsum(acc_0), hsum(acc_1), hsum(acc_2), hsum(acc_3));
        if last {
            if valid {
                for (var j = 0u; j < 4u && 4u * o4 + j < nout; j++) { output[obase + 4u * o4 + j] = s[j] + param(b + j); }
            }
        } else {
            acts[(act_offset(l + 1u) + o4) * ROWS + lid] = max(s + params[b / 4u], vec4<f32>(0.0));
        }
    }
}

// Forward of this invocation's row through every layer but the last, into acts.
fn recompute_hidden(row: u32, valid: bool, lid: u32, lane8: u32) {
    load_input(row, valid, lid);
    dense_first(lid, lane8);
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

// Backward of layer l >= 1 (input width HIDDEN), given grads of its output for every row
// of the tile: adds its weight and bias gradients into this workgroup's slot and replaces
// grads with the gradient of its input (through the ReLU that produced it).
fn backprop_hidden(l: u32, lid: u32, lane8: u32, slot_base: u32) {
    let nout = layer_out(l);
    let w0 = weight_offset(l) / 4u;
    let src = act_offset(l);
    // Input gradient of this invocation's row, W^T g, 8 input vec4s at a time (few
    // loop-carried registers keep llvmpipe's compile time down).
#unroll c HID_F8
#unroll k 8
    var gin_$c_$k: vec4<f32>;
#endunroll
#endunroll
#unroll k HID_T
    var gin_t_$k: vec4<f32>;
#endunroll
#unroll c HID_F8
    {
#unroll k 8
        var a_$k = vec4<f32>(0.0);
#endunroll
        for (var o = 0u; o < nout; o++) {
            let go = vec4<f32>(grads[o * ROWS + lid]);
            let w = params[w0 + o * HID_V4 + 8u * $cu + lane8];
#unroll k 8
            a_$k = fma(subgroupBroadcast(w, $ku), go, a_$k);
#endunroll
        }
#unroll k 8
        gin_$c_$k = a_$k;
#endunroll
    }
#endunroll
    if HID_T > 0u {
#unroll k HID_T
        var a_$k = vec4<f32>(0.0);
#endunroll
        for (var o = 0u; o < nout; o++) {
            let go = vec4<f32>(grads[o * ROWS + lid]);
            let w = params[w0 + o * HID_V4 + 8u * HID_F8 + lane8 % max(HID_T, 1u)];
#unroll k HID_T
            a_$k = fma(subgroupBroadcast(w, $ku), go, a_$k);
#endunroll
        }
#unroll k HID_T
        gin_t_$k = a_$k;
#endunroll
    }
    // Weight gradient over the tile's rows: each invocation owns one output neuron o and
    // accumulates its weight row chunk by chunk; the rows' inputs are broadcast 8 vec4s at a time.
    for (var b = 0u; 8u * b < nout; b += ROWS / 8u) {
        let o = 8u * (b + lid / 8u) + lid % 8u;
        let owns_row = o < nout;
        let og = min(o, nout - 1u);
        let wslot = slot_base + w0 + o * HID_V4;
#unroll c HID_F8
        {
#unroll k 8
            var a_$k = vec4<f32>(0.0);
#endunroll
            for (var s = 0u; s < ROWS; s++) {
                let gv = vec4<f32>(grads[og * ROWS + s]);
                let xv = acts[(src + 8u * $cu + lane8) * ROWS + s];
#unroll k 8
                a_$k = fma(subgroupBroadcast(xv, $ku), gv, a_$k);
#endunroll
            }
            flush8(owns_row, wslot + 8u * $cu, array<vec4<f32>, 8>(a_0, a_1, a_2, a_3, a_4, a_5, a_6, a_7), 8u);
        }
#endunroll
        if HID_T > 0u {
#unroll k HID_T
            var a_$k = vec4<f32>(0.0);
#endunroll
            for (var s = 0u; s < ROWS; s++) {
                let gv = vec4<f32>(grads[og * ROWS + s]);
                let xv = acts[(src + 8u * HID_F8 + lane8 % max(HID_T, 1u)) * ROWS + s];
#unroll k HID_T
                a_$k = fma(subgroupBroadcast(xv, $ku), gv, a_$k);
#endunroll
            }
            var tail = array<vec4<f32>, 8>();
#unroll k HID_T
            tail[$ku] = a_$k;
#endunroll
            flush8(owns_row, wslot + 8u * HID_F8, tail, HID_T);
        }
        var bias_acc = 0.0;
        for (var s = 0u; s < ROWS; s++) { bias_acc += grads[og * ROWS + s]; }
        if owns_row {
            let bo = bias_offset(l) + o;
            slots[slot_base + bo / 4u][bo % 4u] += bias_acc;
        }
    }
    // Everyone has read this layer's output gradients; hand over the input gradients.
    workgroupBarrier();
#unroll c HID_F8
#unroll k 8
    store_grad4(8u * $cu + $ku, relu_mask(gin_$c_$k, acts[(src + 8u * $cu + $ku) * ROWS + lid]), lid);
#endunroll
#endunroll
#unroll k HID_T
    store_grad4(8u * HID_F8 + $ku, relu_mask(gin_t_$k, acts[(src + 8u * HID_F8 + $ku) * ROWS + lid]), lid);
#endunroll
}

// Backward of layer 0 (input width IN_DIM): weight and bias gradients, and the gradient of
// the MLP input when asked for.
fn backprop_first(lid: u32, lane8: u32, slot_base: u32, row: u32, valid: bool) {
    let nout = HIDDEN;
    if P.want_input_grad != 0u {
        // Input gradient of this invocation's row, W^T g, 8 input vec4s at a time (few
        // loop-carried registers keep llvmpipe's compile time down).
#unroll c IN_F8
#unroll k 8
        var gin_$c_$k: vec4<f32>;
#endunroll
#endunroll
#unroll k IN_T
        var gin_t_$k: vec4<f32>;
#endunroll
#unroll c IN_F8
        {
#unroll k 8
            var a_$k = vec4<f32>(0.0);
#endunroll
            for (var o = 0u; o < nout; o++) {
                let go = vec4<f32>(grads[o * ROWS + lid]);
                let w = params[0u + o * IN_V4 + 8u * $cu + lane8];
#unroll k 8
                a_$k = fma(subgroupBroadcast(w, $ku), go, a_$k);
#endunroll
            }
#unroll k 8
            gin_$c_$k = a_$k;
#endunroll
        }
#endunroll
        if IN_T > 0u {
#unroll k IN_T
            var a_$k = vec4<f32>(0.0);
#endunroll
            for (var o = 0u; o < nout; o++) {
                let go = vec4<f32>(grads[o * ROWS + lid]);
                let w = params[0u + o * IN_V4 + 8u * IN_F8 + lane8 % max(IN_T, 1u)];
#unroll k IN_T
                a_$k = fma(subgroupBroadcast(w, $ku), go, a_$k);
#endunroll
            }
#unroll k IN_T
            gin_t_$k = a_$k;
#endunroll
        }

        if valid {
            let ib = row * P.in_stride + P.in_offset;
#unroll c IN_F8
#unroll k 8
            store_row4(ib + 4u * (8u * $cu + $ku), gin_$c_$k);
#endunroll
#endunroll
#unroll k IN_T
            store_row4(ib + 4u * (8u * IN_F8 + $ku), gin_t_$k);
#endunroll
        }
    }
    // Weight gradient over the tile's rows: each invocation owns one output neuron o and
    // accumulates its weight row chunk by chunk; the rows' inputs are broadcast 8 vec4s at a time.
    for (var b = 0u; 8u * b < nout; b += ROWS / 8u) {
        let o = 8u * (b + lid / 8u) + lid % 8u;
        let owns_row = o < nout;
        let og = min(o, nout - 1u);
        let wslot = slot_base + 0u + o * IN_V4;
#unroll c IN_F8
        {
#unroll k 8
            var a_$k = vec4<f32>(0.0);
#endunroll
            for (var s = 0u; s < ROWS; s++) {
                let gv = vec4<f32>(grads[og * ROWS + s]);
                let xv = acts[(8u * $cu + lane8) * ROWS + s];
#unroll k 8
                a_$k = fma(subgroupBroadcast(xv, $ku), gv, a_$k);
#endunroll
            }
            flush8(owns_row, wslot + 8u * $cu, array<vec4<f32>, 8>(a_0, a_1, a_2, a_3, a_4, a_5, a_6, a_7), 8u);
        }
#endunroll
        if IN_T > 0u {
#unroll k IN_T
            var a_$k = vec4<f32>(0.0);
#endunroll
            for (var s = 0u; s < ROWS; s++) {
                let gv = vec4<f32>(grads[og * ROWS + s]);
                let xv = acts[(8u * IN_F8 + lane8 % max(IN_T, 1u)) * ROWS + s];
#unroll k IN_T
                a_$k = fma(subgroupBroadcast(xv, $ku), gv, a_$k);
#endunroll
            }
            var tail = array<vec4<f32>, 8>();
#unroll k IN_T
            tail[$ku] = a_$k;
#endunroll
            flush8(owns_row, wslot + 8u * IN_F8, tail, IN_T);
        }
        var bias_acc = 0.0;
        for (var s = 0u; s < ROWS; s++) { bias_acc += grads[og * ROWS + s]; }
        if owns_row {
            let bo = bias_offset(0u) + o;
            slots[slot_base + bo / 4u][bo % 4u] += bias_acc;
        }
    }
}

// slots[at + k] += acc[k] for k < n. A rolled loop: one lane-by-lane store site instead of
// one per vec4 (llvmpipe compiles each such site into its own lane loop).
fn flush8(owns_row: bool, at: u32, acc: array<vec4<f32>, 8>, n: u32) {
    if !owns_row { return; }
    var a = acc;
    for (var k = 0u; k < n; k++) { slots[at + k] += a[k]; }
}
fn relu_mask(g: vec4<f32>, a: vec4<f32>) -> vec4<f32> { return select(vec4<f32>(0.0), g, a > vec4<f32>(0.0)); }
fn store_grad4(v: u32, g: vec4<f32>, lid: u32) {
    for (var j = 0u; j < 4u; j++) { grads[(4u * v + j) * ROWS + lid] = g[j]; }
}
fn store_row4(base: u32, g: vec4<f32>) {
    grad_input[base] = g.x;
    grad_input[base + 1u] = g.y;
    grad_input[base + 2u] = g.z;
    grad_input[base + 3u] = g.w;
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
        for (var o = 0u; o < OUT_DIM; o++) {
            var v = 0.0;
            if valid { v = grad_output[gbase + o]; }
            grads[o * ROWS + lid] = v;
        }
        for (var l = N_LAYERS - 1u; l > 0u; l--) {
            workgroupBarrier();
            backprop_hidden(l, lid, lane8, slot_base);
        }
        workgroupBarrier();
        backprop_first(lid, lane8, slot_base, row, valid);
    }
}
