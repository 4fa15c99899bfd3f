// Fused MLP, forward and backward for adapters with subgroups of at least 8 lanes and
// widths that are multiples of 8. Layout, bindings and slot scheme: mlp_layout.wgsl.
//
// Why this shape: on a software adapter (llvmpipe, Mesa 25) every invocation is a SIMD lane,
// and a storage or workgroup load whose address differs between lanes is done lane by lane
// with a branch per lane and component; so is one inside a loop even when every lane reads
// the same word. A uniform-buffer load with per-lane addresses is a branch-free gather, and
// a loop-carried private value that does not fit the CPU's vector registers is spilled. So:
// - each invocation holds vectors in named vec4 registers (`#unroll`: constant indices, no
//   per-lane indexing) that it dots with matrix rows (DOT4X2 below);
// - the matrix is read 8 vec4s at a time, one per lane, and handed to every lane with
//   subgroupBroadcast: one gather feeds 8 lanes' worth of weights;
// - the weights come from uniform buffers where they fit (flag UNIFORM_WEIGHTS; the host
//   binds each layer group's range of the parameters and of W^T), else from storage;
// - a workgroup is one subgroup of LANES = 8 invocations and each owns two rows of the
//   tile's ROWS = 16 (rows lid and lid + LANES), so each gathered and broadcast weight
//   feeds two rows, and the weight gradient can take every row's inputs from the lanes'
//   registers by broadcast instead of from workgroup memory;
// - the forward keeps each row's activations between layers in private arrays, read at
//   constant indices (vector loads); only the backward, which recomputes them, keeps them
//   in workgroup memory for the tile.
// The forward dots a row's activations with W's rows; the backward dots a row's output
// gradient with the rows of W^T (`transpose_weights`) for the input gradient, and sums
// g[s][o] x[s][.] over the tile's rows for the weight gradient, with lane o holding the
// column g[.][o] and x[s] broadcast from the lane that owns row s.
//
// Host constants of this file: ROWS (16); IN_V4, HID_V4 (widths in vec4s); and as full
// chunks of 8 vec4s then the rest (the unroll counts): IN_F8 / IN_T, HID_F8 / HID_T and
// OUT_F8 / OUT_T (the output width, padded to vec4s). naga 30 takes the subgroup builtins
// without an `enable`.
#import mlp_layout

const LANES: u32 = 8u;
// Every layer's input for the tile's rows: acts[v * ROWS + s] holds features 4v..4v+3 of
// row s (as in a row's registers, so loading them is one vec4 per register).
var<workgroup> acts: array<vec4<f32>, ACT_V4 * ROWS>;
// d loss / d (one layer's output, then its input), feature-major: feature o of row s is
// grads[o * ROWS + s], so four rows of one feature are four neighbours. A scalar array:
// llvmpipe turns a runtime component index into a vec4 into a load of the whole vec4.
// Features: the widest layer input, or the output padded to vec4s.
const GRAD_W: u32 = max(MAXW, 4u * OUT_V4);
var<workgroup> grads: array<f32, GRAD_W * ROWS>;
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

// W^T of layer l starts at vec4 wt_offset(l): layer_in(l) rows of ceil(layer_out(l) / 4)
// vec4s, zero past layer_out(l). Every layer but the last has HIDDEN outputs.
fn wt_offset(l: u32) -> u32 {
    if l == 0u { return 0u; }
    return IN_DIM * HIDDEN / 4u + (l - 1u) * HIDDEN * HIDDEN / 4u;
}
const WT_V4: u32 = IN_DIM * HIDDEN / 4u + (N_LAYERS - 2u) * HIDDEN * HIDDEN / 4u + HIDDEN * OUT_V4;

// The weights in three groups: layer 0, the hidden layers 1..N_LAYERS-2 (from the first
// one's W to the last one's, biases between included), and the last layer; and W^T in the
// same groups. `*4(i, r)` reads vec4 i of a group (r: see DOT4X2); `w_base` and `wt_base`
// give where layer l starts in its group.
#ifdef UNIFORM_WEIGHTS
// Host constants W0_V4, WH_V4, WL_V4, WT0_V4, WTH_V4, WTL_V4: each group's length in vec4s
// (at least 1); the host binds those ranges of the parameters and of params_t.
@group(0) @binding(9) var<uniform> w_first: array<vec4<f32>, W0_V4>;
@group(0) @binding(10) var<uniform> w_hidden: array<vec4<f32>, WH_V4>;
@group(0) @binding(11) var<uniform> w_last: array<vec4<f32>, WL_V4>;
@group(0) @binding(12) var<uniform> wt_first: array<vec4<f32>, WT0_V4>;
@group(0) @binding(13) var<uniform> wt_hidden: array<vec4<f32>, WTH_V4>;
@group(0) @binding(14) var<uniform> wt_last: array<vec4<f32>, WTL_V4>;
fn w_first4(i: u32, r: u32) -> vec4<f32> { return w_first[i]; }
fn w_hidden4(i: u32, r: u32) -> vec4<f32> { return w_hidden[i]; }
fn w_last4(i: u32, r: u32) -> vec4<f32> { return w_last[i]; }
fn wt_first4(i: u32, r: u32) -> vec4<f32> { return wt_first[i]; }
fn wt_hidden4(i: u32, r: u32) -> vec4<f32> { return wt_hidden[i]; }
fn wt_last4(i: u32, r: u32) -> vec4<f32> { return wt_last[i]; }
#else
fn w_first4(i: u32, r: u32) -> vec4<f32> { return params[i]; }
fn w_hidden4(i: u32, r: u32) -> vec4<f32> { return params[weight_offset(1u) / 4u + i]; }
fn w_last4(i: u32, r: u32) -> vec4<f32> { return params[weight_offset(N_LAYERS - 1u) / 4u + i]; }
fn wt_first4(i: u32, r: u32) -> vec4<f32> { return params_t[i]; }
fn wt_hidden4(i: u32, r: u32) -> vec4<f32> { return params_t[wt_offset(1u) + i]; }
fn wt_last4(i: u32, r: u32) -> vec4<f32> { return params_t[wt_offset(N_LAYERS - 1u) + i]; }
#endif
fn w_base(l: u32) -> u32 {
    if l == 0u || l + 1u == N_LAYERS { return 0u; }
    return (weight_offset(l) - weight_offset(1u)) / 4u;
}
fn wt_base(l: u32) -> u32 {
    if l == 0u || l + 1u == N_LAYERS { return 0u; }
    return wt_offset(l) - wt_offset(1u);
}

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

// s = vec4(dot(SRC(at_r ..), REG) for r < 4) and sb the same with REGB: two vectors (see
// LOAD) against four rows of a vec4 matrix, which start at at_0..at_3 and are read through
// SRC(vec4 index, r). Lane k of each 8 loads the k-th vec4 of a chunk; subgroupBroadcast
// hands it to all, and each broadcast feeds both vectors.
#macro DOT4X2 SRC REG REGB F8 T
#unroll r 4
    var acc_$r = vec4<f32>(0.0);
    var bcc_$r = vec4<f32>(0.0);
#unroll c $F8
    {
        let w = $SRC(at_$r + 8u * $cu + lane8, $ru);
#unroll k 8
        {
            let wk = subgroupBroadcast(w, $ku);
            acc_$r = fma(wk, $REG_$c_$k, acc_$r);
            bcc_$r = fma(wk, $REGB_$c_$k, bcc_$r);
        }
#endunroll
    }
#endunroll
    if $T > 0u {
        let w = $SRC(at_$r + 8u * $F8 + lane8 % max($T, 1u), $ru);
#unroll k $T
        {
            let wk = subgroupBroadcast(w, $ku);
            acc_$r = fma(wk, $REG_t_$k, acc_$r);
            bcc_$r = fma(wk, $REGB_t_$k, bcc_$r);
        }
#endunroll
    }
#endunroll
    let s = vec4<f32>(hsum(acc_0), hsum(acc_1), hsum(acc_2), hsum(acc_3));
    let sb = vec4<f32>(hsum(bcc_0), hsum(bcc_1), hsum(bcc_2), hsum(bcc_3));
#endmacro

// Layer l's forward for an input width of NV = 8 F8 + T vec4s, weights read through WSRC,
// for both of this invocation's rows. Hidden layers write ReLU(W x + b) to the next layer's
// acts; the output layer writes W x + b to `output`.
#macro DENSE NAME F8 T NV WSRC
fn dense_$NAME(l: u32, lid: u32, lane8: u32, row: u32, valid: bool, valid_b: bool) {
    let src = act_offset(l);
    let lid_b = lid + LANES;
#expand LOAD x act_row4 src lid $F8 $T
#expand LOAD y act_row4 src lid_b $F8 $T
    let w0 = w_base(l);
    let nout = layer_out(l);
    let last = l + 1u == N_LAYERS;
    let obase = row * P.out_stride + P.out_offset;
    let obase_b = (row + LANES) * P.out_stride + P.out_offset;
    for (var o4 = 0u; 4u * o4 < nout; o4++) {
#unroll r 4
        // Rows past the output layer's width repeat its last row (and are not stored).
        let at_$r = w0 + min(4u * o4 + $ru, nout - 1u) * $NV;
#endunroll
#expand DOT4X2 $WSRC x y $F8 $T
        let b = bias_offset(l) + 4u * o4;
        if last {
            for (var j = 0u; j < 4u && 4u * o4 + j < nout; j++) {
                let bj = param(b + j);
                if valid { output[obase + 4u * o4 + j] = s[j] + bj; }
                if valid_b { output[obase_b + 4u * o4 + j] = sb[j] + bj; }
            }
        } else {
            let bias = params[b / 4u];
            set_act_row4(act_offset(l + 1u) + o4, lid, max(s + bias, vec4<f32>(0.0)));
            set_act_row4(act_offset(l + 1u) + o4, lid_b, max(sb + bias, vec4<f32>(0.0)));
        }
    }
}
#endmacro
#expand DENSE first IN_F8 IN_T IN_V4 w_first4
#expand DENSE hidden HID_F8 HID_T HID_V4 w_hidden4
#expand DENSE last HID_F8 HID_T HID_V4 w_last4

// The forward alone keeps each row's activations in private arrays instead of workgroup
// memory: a private array read at a constant index is one vector load, where a workgroup
// read at a per-lane offset is a loop over the lanes. REG as in LOAD, from array ARR.
#macro LOADP REG ARR F8 T
#unroll c $F8
#unroll k 8
    let $REG_$c_$k = $ARR[8u * $cu + $ku];
#endunroll
#endunroll
#unroll k $T
    let $REG_t_$k = $ARR[8u * $F8 + $ku];
#endunroll
#endmacro

// Layer l's forward as DENSE, from the private arrays xin / yin of both rows into xout /
// yout (hidden layers) or `output` (the last).
#macro DENSEP NAME F8 T NV WSRC
fn densep_$NAME(l: u32, lane8: u32, row: u32, valid: bool, valid_b: bool,
                xin: ptr<function, array<vec4<f32>, MAXV>>, yin: ptr<function, array<vec4<f32>, MAXV>>,
                xout: ptr<function, array<vec4<f32>, MAXV>>, yout: ptr<function, array<vec4<f32>, MAXV>>) {
#expand LOADP x (*xin) $F8 $T
#expand LOADP y (*yin) $F8 $T
    let w0 = w_base(l);
    let nout = layer_out(l);
    let last = l + 1u == N_LAYERS;
    let obase = row * P.out_stride + P.out_offset;
    let obase_b = (row + LANES) * P.out_stride + P.out_offset;
    for (var o4 = 0u; 4u * o4 < nout; o4++) {
#unroll r 4
        let at_$r = w0 + min(4u * o4 + $ru, nout - 1u) * $NV;
#endunroll
#expand DOT4X2 $WSRC x y $F8 $T
        let b = bias_offset(l) + 4u * o4;
        if last {
            for (var j = 0u; j < 4u && 4u * o4 + j < nout; j++) {
                let bj = param(b + j);
                if valid { output[obase + 4u * o4 + j] = s[j] + bj; }
                if valid_b { output[obase_b + 4u * o4 + j] = sb[j] + bj; }
            }
        } else {
            let bias = params[b / 4u];
            (*xout)[o4] = max(s + bias, vec4<f32>(0.0));
            (*yout)[o4] = max(sb + bias, vec4<f32>(0.0));
        }
    }
}
#endmacro
#expand DENSEP first IN_F8 IN_T IN_V4 w_first4
#expand DENSEP hidden HID_F8 HID_T HID_V4 w_hidden4
#expand DENSEP last HID_F8 HID_T HID_V4 w_last4

// Input row `row` into x (zeros past the last row), encoded where the input is raw.
fn load_input_p(row: u32, valid: bool, x: ptr<function, array<vec4<f32>, MAXV>>) {
    let base = row * P.in_stride + P.in_offset;
#ifdef ENCODED_INPUT
    encode_input(base, valid, x);
#else
    for (var i = 0u; i < IN_V4; i++) {
        var v = vec4<f32>(0.0);
        if valid {
            let b = base + 4u * i;
            v = vec4<f32>(input[b], input[b + 1u], input[b + 2u], input[b + 3u]);
        }
        (*x)[i] = v;
    }
#endif
}

// One input vec4 V of the weight gradient for lane o's output: sum over the tile's 16 rows
// of g[s][o] x[s][V], x[s] broadcast from the lane that owns row s (XA: the lanes' first
// rows 0..7, XB: their second rows 8..15), added into this workgroup's slot.
#macro WGRAD XA XB V
    {
        var acc = vec4<f32>(0.0);
#unroll q 4
        acc = fma(vec4<f32>(ca0[$q]), subgroupBroadcast($XA, $qu), acc);
        acc = fma(vec4<f32>(ca1[$q]), subgroupBroadcast($XA, $qu + 4u), acc);
        acc = fma(vec4<f32>(cb0[$q]), subgroupBroadcast($XB, $qu), acc);
        acc = fma(vec4<f32>(cb1[$q]), subgroupBroadcast($XB, $qu + 4u), acc);
#endunroll
        if o < nout { slots[wrow + $V] += acc; }
    }
#endmacro

// Layer l's backward, for an input width of NV = 8 F8 + T vec4s and an output width of
// ONV = 8 OF8 + OT vec4s, W^T read through WTSRC, given grads of its output for every row
// of the tile: adds its weight and bias gradients into this workgroup's slot, then replaces
// grads with the gradient of its input (through the ReLU that produced it). Layer 0 writes
// its input gradient to grad_input instead, when asked for.
#macro BACKPROP NAME F8 T NV OF8 OT ONV WTSRC
fn backprop_$NAME(l: u32, lid: u32, lane8: u32, slot_base: u32, row: u32, valid: bool, valid_b: bool) {
    let nout = layer_out(l);
    let src = act_offset(l);
    let lid_b = lid + LANES;
    // Weight gradient: lane o holds the column g[.][o] of the tile (ca: rows 0..7, cb: rows
    // 8..15, four per vec4).
    for (var ob = 0u; ob < nout; ob += LANES) {
        let o = ob + lid;
        let og = min(o, nout - 1u);
        let ca0 = grad_col4(0u, og);
        let ca1 = grad_col4(1u, og);
        let cb0 = grad_col4(2u, og);
        let cb1 = grad_col4(3u, og);
        let wrow = slot_base + weight_offset(l) / 4u + o * $NV;
        for (var v = 0u; v < $NV; v++) {
            let xa = act_row4(src + v, lid);
            let xb = act_row4(src + v, lid_b);
#expand WGRAD xa xb v
        }
        if o < nout {
            let bo = bias_offset(l) + o;
            slots[slot_base + bo / 4u][bo % 4u] += hsum(ca0 + ca1 + cb0 + cb1);
        }
    }
    // Both rows' output gradients, for the input gradient below.
#expand LOAD ga grad_row4 0u lid $OF8 $OT
#expand LOAD gb grad_row4 0u lid_b $OF8 $OT
    // Every row's output gradients have been read: replace them with input gradients.
    workgroupBarrier();
    if l > 0u || P.input_grad_v4 != 0u {
        let t0 = wt_base(l);
        let ib = row * P.gin_stride + P.gin_offset;
        let ib_b = (row + LANES) * P.gin_stride + P.gin_offset;
        // Layer 0: only the columns whose gradient is asked for.
        let n4 = select($NV, min($NV, P.input_grad_v4), l == 0u);
        for (var i4 = 0u; i4 < n4; i4++) {
#unroll r 4
            let at_$r = t0 + (4u * i4 + $ru) * $ONV;
#endunroll
#expand DOT4X2 $WTSRC ga gb $OF8 $OT
            if l > 0u {
                set_grad_row4(i4, lid, relu_mask(s, act_row4(src + i4, lid)));
                set_grad_row4(i4, lid_b, relu_mask(sb, act_row4(src + i4, lid_b)));
            } else {
                if valid { store_row4(ib + 4u * i4, s); }
                if valid_b { store_row4(ib_b + 4u * i4, sb); }
            }
        }
    }
}
#endmacro
#expand BACKPROP first IN_F8 IN_T IN_V4 HID_F8 HID_T HID_V4 wt_first4
#expand BACKPROP hidden HID_F8 HID_T HID_V4 HID_F8 HID_T HID_V4 wt_hidden4
#expand BACKPROP last HID_F8 HID_T HID_V4 OUT_F8 OUT_T OUT_V4 wt_last4

fn relu_mask(g: vec4<f32>, a: vec4<f32>) -> vec4<f32> { return select(vec4<f32>(0.0), g, a > vec4<f32>(0.0)); }
fn store_row4(base: u32, g: vec4<f32>) {
    grad_input[base] = g.x;
    grad_input[base + 1u] = g.y;
    grad_input[base + 2u] = g.z;
    grad_input[base + 3u] = g.w;
}

// Loads input row `row` into tile row s of acts (zeros past the last row), encoding it
// where the input is raw (ENCODED_INPUT).
fn load_input(row: u32, valid: bool, s: u32) {
    let base = row * P.in_stride + P.in_offset;
#ifdef ENCODED_INPUT
    var x: array<vec4<f32>, MAXV>;
    encode_input(base, valid, &x);
#unroll i IN_V4
    set_act_row4($iu, s, x[$iu]);
#endunroll
#else
    for (var i = 0u; i < IN_V4; i++) {
        var v = vec4<f32>(0.0);
        if valid {
            let b = base + 4u * i;
            v = vec4<f32>(input[b], input[b + 1u], input[b + 2u], input[b + 3u]);
        }
        set_act_row4(i, s, v);
    }
#endif
}

// Loads the output gradient of row `row` into tile row s of grads (zeros past the last row
// and past OUT_DIM).
fn load_grad_output(row: u32, valid: bool, s: u32) {
    let gbase = row * P.out_stride + P.out_offset;
    for (var o4 = 0u; o4 < OUT_V4; o4++) {
        var g = vec4<f32>(0.0);
        for (var j = 0u; j < 4u; j++) {
            if valid && 4u * o4 + j < OUT_DIM { g[j] = grad_output[gbase + 4u * o4 + j]; }
        }
        set_grad_row4(o4, s, g);
    }
}

// Forward of this invocation's two rows through every layer but the last, into acts.
fn recompute_hidden(row: u32, valid: bool, valid_b: bool, lid: u32, lane8: u32) {
    load_input(row, valid, lid);
    load_input(row + LANES, valid_b, lid + LANES);
    dense_first(0u, lid, lane8, row, valid, valid_b);
    for (var l = 1u; l + 1u < N_LAYERS; l++) { dense_hidden(l, lid, lane8, row, valid, valid_b); }
}

@compute @workgroup_size(LANES)
fn forward_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(subgroup_invocation_id) lane: u32) {
    // Rows belong to subgroup lanes (a workgroup is one subgroup), so that a broadcast from
    // lane s reaches row s's values.
    let lid = lane;
    let row = (wid.x + wid.y * nwg.x) * ROWS + lid;
    let valid = row < P.n_rows;
    let valid_b = row + LANES < P.n_rows;
    let lane8 = lane % 8u;
    var xa: array<vec4<f32>, MAXV>;
    var ya: array<vec4<f32>, MAXV>;
    var xb: array<vec4<f32>, MAXV>;
    var yb: array<vec4<f32>, MAXV>;
    load_input_p(row, valid, &xa);
    load_input_p(row + LANES, valid_b, &ya);
    densep_first(0u, lane8, row, valid, valid_b, &xa, &ya, &xb, &yb);
    for (var l = 1u; l + 1u < N_LAYERS; l++) {
        densep_hidden(l, lane8, row, valid, valid_b, &xb, &yb, &xa, &ya);
        xb = xa;
        yb = ya;
    }
    densep_last(N_LAYERS - 1u, lane8, row, valid, valid_b, &xb, &yb, &xa, &ya);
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

@compute @workgroup_size(LANES)
fn backward_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(subgroup_invocation_id) lane: u32) {
    // Rows belong to subgroup lanes, as in the forward.
    let lid = lane;
    let slot = wid.x + wid.y * nwg.x;
    let n_groups = nwg.x * nwg.y;
    let n_tiles = (P.n_rows + ROWS - 1u) / ROWS;
    let slot_base = slot * P.n_params_v4;
    let lane8 = lane % 8u;
    for (var tile = slot; tile < n_tiles; tile += n_groups) {
        let row = tile * ROWS + lid;
        let valid = row < P.n_rows;
        let valid_b = row + LANES < P.n_rows;
        // The previous tile's last readers of acts and grads are done.
        workgroupBarrier();
        recompute_hidden(row, valid, valid_b, lid, lane8);
        load_grad_output(row, valid, lid);
        load_grad_output(row + LANES, valid_b, lid + LANES);
        workgroupBarrier();
        backprop_last(N_LAYERS - 1u, lid, lane8, slot_base, row, valid, valid_b);
        for (var l = N_LAYERS - 2u; l > 0u; l--) {
            workgroupBarrier();
            backprop_hidden(l, lid, lane8, slot_base, row, valid, valid_b);
        }
        workgroupBarrier();
        backprop_first(0u, lid, lane8, slot_base, row, valid, valid_b);
    }
}
