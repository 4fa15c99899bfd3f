// Fused MLP for GPUs: forward and backward over tiles of TILE_ROWS rows held in workgroup
// memory, with workgroups of WG_SIZE (64-256) invocations. Chosen on discrete GPUs and on
// adapters with subgroups of 32 or more lanes; the tests force it on lavapipe too.
//
// - Every layer's input for the tile's rows stays in workgroup memory (`acts`), the weights
//   are staged there in chunks of whole rows (`wtile`, rows padded by one vec4 so that
//   neighbouring invocations reading different rows do not share a bank).
// - Each invocation computes a register block of two rows x four outputs (forward) or two
//   rows x one vec4 of inputs (input gradient): per vec4 of the reduction it loads 6 vec4s
//   for 32 multiply-adds.
// - The backward's weight and bias gradients are register accumulators that each invocation
//   keeps across all the tiles its workgroup visits (it owns fixed 4x4 blocks of every
//   layer's dW); the workgroup writes its slot once, at the end, with no clear before.
// - The forward runs one tile per workgroup (n / TILE_ROWS workgroups, enough to fill a
//   GPU); the backward runs as many workgroups as there are slots.
//
// Layout and bindings: mlp_layout.wgsl. Host constants of this file: TILE_ROWS (even),
// WG_SIZE, WTILE_V4 (weight chunk, in vec4s), W_PER_INV and B_PER_INV (weight blocks and bias
// vec4s each invocation owns), G_PER_INV (input-gradient units per invocation).
#import mlp_layout

const HID_V4: u32 = HIDDEN / 4u;
const PAIRS: u32 = TILE_ROWS / 2u;

var<workgroup> acts: array<vec4<f32>, TILE_ROWS * ACT_V4>;  // layer l's input at act_base(l)
var<workgroup> otile: array<vec4<f32>, TILE_ROWS * OUT_V4>; // last layer's output / its gradient
var<workgroup> wtile: array<vec4<f32>, WTILE_V4>;

// Where layer l's input rows start in acts (rows of layer_in(l) / 4 vec4s).
fn act_base(l: u32) -> u32 { return TILE_ROWS * act_offset(l); }
// Rows of layer l's weights one chunk holds (a multiple of 4, at most the padded width).
fn chunk_rows(l: u32) -> u32 {
    return min(round4(layer_out(l)), (WTILE_V4 / (layer_in(l) / 4u + 1u)) & ~3u);
}

// Cooperatively copies rows [r0, r0 + nr) of layer l's weights into wtile (rows past the
// layer's width are zero). Must be called by the whole workgroup; the barrier before it
// also orders every earlier write to acts and otile before the reads that follow.
fn stage_rows(l: u32, r0: u32, nr: u32, lid: u32) {
    let nin4 = layer_in(l) / 4u;
    let w4 = weight_offset(l) / 4u;
    let nout = layer_out(l);
    workgroupBarrier();
    for (var k = lid; k < nr * nin4; k += WG_SIZE) {
        let r = r0 + k / nin4;
        var w = vec4<f32>(0.0);
        if r < nout { w = params[w4 + r * nin4 + k % nin4]; }
        wtile[(k / nin4) * (nin4 + 1u) + k % nin4] = w;
    }
    workgroupBarrier();
}

// The tile's input rows into acts (zeros past the last row), encoded where the input is raw.
fn load_input_tile(tile: u32, lid: u32) {
#ifdef ENCODED_INPUT
    for (var r = lid; r < TILE_ROWS; r += WG_SIZE) {
        let row = tile * TILE_ROWS + r;
        var x: array<vec4<f32>, MAXV>;
        encode_input(row * P.in_stride + P.in_offset, row < P.n_rows, &x);
        for (var i = 0u; i < IN_DIM / 4u; i++) { acts[r * (IN_DIM / 4u) + i] = x[i]; }
    }
#else
    for (var k = lid; k < TILE_ROWS * (IN_DIM / 4u); k += WG_SIZE) {
        let r = k / (IN_DIM / 4u);
        let row = tile * TILE_ROWS + r;
        var v = vec4<f32>(0.0);
        if row < P.n_rows {
            let b = row * P.in_stride + P.in_offset + 4u * (k % (IN_DIM / 4u));
            v = vec4<f32>(input[b], input[b + 1u], input[b + 2u], input[b + 3u]);
        }
        acts[k] = v;
    }
#endif
}

// The tile's output gradient into otile (zeros past the last row and past OUT_DIM).
fn load_grad_output_tile(tile: u32, lid: u32) {
    for (var k = lid; k < TILE_ROWS * OUT_V4; k += WG_SIZE) {
        let row = tile * TILE_ROWS + k / OUT_V4;
        let o0 = 4u * (k % OUT_V4);
        var g = vec4<f32>(0.0);
        for (var j = 0u; j < 4u; j++) {
            if row < P.n_rows && o0 + j < OUT_DIM { g[j] = grad_output[row * P.out_stride + P.out_offset + o0 + j]; }
        }
        otile[k] = g;
    }
}

fn store_output(l: u32, r: u32, o4: u32, y: vec4<f32>) {
    if l + 1u == N_LAYERS {
        otile[r * OUT_V4 + o4] = y;
    } else {
        acts[act_base(l + 1u) + r * HID_V4 + o4] = y;
    }
}

// Layer l for every row of the tile: act(W_l x + b_l), ReLU on all but the last layer,
// into the next layer's input rows (or otile). Callers pass the widths as constants so
// that every loop has a constant trip count once inlined.
fn dense_tile(l: u32, nin: u32, nout: u32, lid: u32) {
    let nin4 = nin / 4u;
    let ws = nin4 + 1u;
    let nout_pad = round4(nout);
    let rpt = chunk_rows(l);
    let src = act_base(l);
    let b4 = bias_offset(l) / 4u;
    for (var r0 = 0u; r0 < nout_pad; r0 += rpt) {
        let nr = min(rpt, nout_pad - r0);
        stage_rows(l, r0, nr, lid);
        let n4 = nr / 4u;
        // Neighbouring invocations take neighbouring outputs of the same rows: the rows'
        // loads are broadcasts, the weight rows are padded apart.
        for (var u = lid; u < PAIRS * n4; u += WG_SIZE) {
            let c = 4u * (u % n4);
            let ra = 2u * (u / n4);
            var a0 = vec4<f32>(0.0);
            var a1 = vec4<f32>(0.0);
            var a2 = vec4<f32>(0.0);
            var a3 = vec4<f32>(0.0);
            var b0 = vec4<f32>(0.0);
            var b1 = vec4<f32>(0.0);
            var b2 = vec4<f32>(0.0);
            var b3 = vec4<f32>(0.0);
            for (var i = 0u; i < nin4; i++) {
                let xa = acts[src + ra * nin4 + i];
                let xb = acts[src + (ra + 1u) * nin4 + i];
                let w0 = wtile[c * ws + i];
                let w1 = wtile[(c + 1u) * ws + i];
                let w2 = wtile[(c + 2u) * ws + i];
                let w3 = wtile[(c + 3u) * ws + i];
                a0 += w0 * xa;
                a1 += w1 * xa;
                a2 += w2 * xa;
                a3 += w3 * xa;
                b0 += w0 * xb;
                b1 += w1 * xb;
                b2 += w2 * xb;
                b3 += w3 * xb;
            }
            let o = r0 + c;
            let keep = vec4<u32>(o, o + 1u, o + 2u, o + 3u) < vec4<u32>(nout);
            let bias = select(vec4<f32>(0.0), params[b4 + o / 4u], keep);
            var ya = vec4<f32>(hsum(a0), hsum(a1), hsum(a2), hsum(a3)) + bias;
            var yb = vec4<f32>(hsum(b0), hsum(b1), hsum(b2), hsum(b3)) + bias;
            if l + 1u < N_LAYERS {
                ya = max(ya, vec4<f32>(0.0));
                yb = max(yb, vec4<f32>(0.0));
            }
            store_output(l, ra, o / 4u, ya);
            store_output(l, ra + 1u, o / 4u, yb);
        }
    }
}

// Every layer but the last, for the tile's rows (its input already in acts).
fn hidden_tile(lid: u32) {
    dense_tile(0u, IN_DIM, HIDDEN, lid);
    for (var l = 1u; l + 1u < N_LAYERS; l++) { dense_tile(l, HIDDEN, HIDDEN, lid); }
}

@compute @workgroup_size(WG_SIZE)
fn forward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = wid.x + wid.y * nwg.x;
    load_input_tile(tile, lid);
    hidden_tile(lid);
    dense_tile(N_LAYERS - 1u, HIDDEN, OUT_DIM, lid);
    workgroupBarrier();
    for (var k = lid; k < TILE_ROWS * OUT_DIM; k += WG_SIZE) {
        let r = k / OUT_DIM;
        let o = k % OUT_DIM;
        let row = tile * TILE_ROWS + r;
        if row < P.n_rows { output[row * P.out_stride + P.out_offset + o] = otile[r * OUT_V4 + o / 4u][o % 4u]; }
    }
}

// The gradient of layer l's output, row r, outputs 4*o4..: otile for the last layer, else
// the next layer's input rows (overwritten in place by their gradient).
fn layer_grad(l: u32, r: u32, o4: u32) -> vec4<f32> {
    if l + 1u == N_LAYERS { return otile[r * OUT_V4 + o4]; }
    return acts[act_base(l + 1u) + r * HID_V4 + o4];
}

// First weight block (4 outputs x one vec4 of inputs) and first bias vec4 of layer l in the
// invocations' shared numbering of blocks.
fn block_offset(l: u32) -> u32 {
    if l == 0u { return 0u; }
    return (HIDDEN / 4u) * (IN_DIM / 4u) + (l - 1u) * HID_V4 * HID_V4;
}
fn bias_block_offset(l: u32) -> u32 { return l * HID_V4; }

// dW_l += g^T x and db_l += sum g over the tile's rows, into this invocation's blocks.
fn accumulate_layer(l: u32, lid: u32, wacc: ptr<function, array<mat4x4<f32>, W_PER_INV>>,
                    bacc: ptr<function, array<vec4<f32>, B_PER_INV>>) {
    let nin4 = layer_in(l) / 4u;
    let nout4 = round4(layer_out(l)) / 4u;
    let src = act_base(l);
    let first = block_offset(l);
    for (var j = 0u; j < W_PER_INV; j++) {
        let e = j * WG_SIZE + lid;
        if e >= first && e < first + nout4 * nin4 {
            // Neighbouring invocations take neighbouring input vec4s of the same outputs.
            let o4 = (e - first) / nin4;
            let i = (e - first) % nin4;
            var m = (*wacc)[j];
            for (var r = 0u; r < TILE_ROWS; r++) {
                let g = layer_grad(l, r, o4);
                let x = acts[src + r * nin4 + i];
                m[0] += g.x * x;
                m[1] += g.y * x;
                m[2] += g.z * x;
                m[3] += g.w * x;
            }
            (*wacc)[j] = m;
        }
    }
    let bfirst = bias_block_offset(l);
    for (var j = 0u; j < B_PER_INV; j++) {
        let e = j * WG_SIZE + lid;
        if e >= bfirst && e < bfirst + nout4 {
            var s = vec4<f32>(0.0);
            for (var r = 0u; r < TILE_ROWS; r++) { s += layer_grad(l, r, e - bfirst); }
            (*bacc)[j] += s;
        }
    }
}

// g W_l for the tile's rows: through the ReLU into layer l's input rows (in place, so they
// become the previous layer's output gradient), or for l = 0 into grad_input's asked
// columns. Widths as constants, as in dense_tile.
fn input_grad_tile(l: u32, nin: u32, nout: u32, tile: u32, lid: u32) {
    let nin4 = nin / 4u;
    let ws = nin4 + 1u;
    let nout_pad = round4(nout);
    let rpt = chunk_rows(l);
    var acc: array<vec4<f32>, 2u * G_PER_INV>;
    for (var j = 0u; j < 2u * G_PER_INV; j++) { acc[j] = vec4<f32>(0.0); }
    for (var r0 = 0u; r0 < nout_pad; r0 += rpt) {
        let nr = min(rpt, nout_pad - r0);
        stage_rows(l, r0, nr, lid);
        for (var j = 0u; j < G_PER_INV; j++) {
            let u = j * WG_SIZE + lid;
            if u < PAIRS * nin4 {
                let i = u % nin4;
                let ra = 2u * (u / nin4);
                var sa = acc[2u * j];
                var sb = acc[2u * j + 1u];
                for (var q = 0u; q < nr; q += 4u) {
                    let ga = layer_grad(l, ra, (r0 + q) / 4u);
                    let gb = layer_grad(l, ra + 1u, (r0 + q) / 4u);
                    let w0 = wtile[q * ws + i];
                    let w1 = wtile[(q + 1u) * ws + i];
                    let w2 = wtile[(q + 2u) * ws + i];
                    let w3 = wtile[(q + 3u) * ws + i];
                    sa += ga.x * w0 + ga.y * w1 + ga.z * w2 + ga.w * w3;
                    sb += gb.x * w0 + gb.y * w1 + gb.z * w2 + gb.w * w3;
                }
                acc[2u * j] = sa;
                acc[2u * j + 1u] = sb;
            }
        }
    }
    // Every invocation is past the chunks' barriers, so no one still reads layer l's input
    // rows for its weight gradient; each element is read for its mask and written by one.
    for (var j = 0u; j < G_PER_INV; j++) {
        let u = j * WG_SIZE + lid;
        if u < PAIRS * nin4 {
            let i = u % nin4;
            let ra = 2u * (u / nin4);
            for (var h = 0u; h < 2u; h++) {
                let g = acc[2u * j + h];
                if l > 0u {
                    let a = act_base(l) + (ra + h) * nin4 + i;
                    acts[a] = select(vec4<f32>(0.0), g, acts[a] > vec4<f32>(0.0));
                } else {
                    let row = tile * TILE_ROWS + ra + h;
                    if row < P.n_rows && i < P.input_grad_v4 {
                        let b = row * P.gin_stride + P.gin_offset + 4u * i;
                        grad_input[b] = g.x;
                        grad_input[b + 1u] = g.y;
                        grad_input[b + 2u] = g.z;
                        grad_input[b + 3u] = g.w;
                    }
                }
            }
        }
    }
}

@compute @workgroup_size(WG_SIZE)
fn backward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let slot = wid.x + wid.y * nwg.x;
    let n_groups = nwg.x * nwg.y;
    let n_tiles = (P.n_rows + TILE_ROWS - 1u) / TILE_ROWS;
    var wacc: array<mat4x4<f32>, W_PER_INV>;
    var bacc: array<vec4<f32>, B_PER_INV>;
    for (var j = 0u; j < W_PER_INV; j++) { wacc[j] = mat4x4<f32>(); }
    for (var j = 0u; j < B_PER_INV; j++) { bacc[j] = vec4<f32>(0.0); }
    for (var tile = slot; tile < n_tiles; tile += n_groups) {
        // The previous tile's last readers of acts and otile are done.
        workgroupBarrier();
        load_input_tile(tile, lid);
        load_grad_output_tile(tile, lid);
        hidden_tile(lid);
        workgroupBarrier();
        accumulate_layer(N_LAYERS - 1u, lid, &wacc, &bacc);
        input_grad_tile(N_LAYERS - 1u, HIDDEN, OUT_DIM, tile, lid);
        for (var l = N_LAYERS - 2u; l > 0u; l--) {
            workgroupBarrier();
            accumulate_layer(l, lid, &wacc, &bacc);
            input_grad_tile(l, HIDDEN, HIDDEN, tile, lid);
        }
        workgroupBarrier();
        accumulate_layer(0u, lid, &wacc, &bacc);
        if P.input_grad_v4 != 0u { input_grad_tile(0u, IN_DIM, HIDDEN, tile, lid); }
    }
    // The slot, written once: every weight block and bias vec4 has one owner.
    let slot_base = slot * P.n_params_v4;
    for (var j = 0u; j < W_PER_INV; j++) {
        let e = j * WG_SIZE + lid;
        for (var l = 0u; l < N_LAYERS; l++) {
            let nin4 = layer_in(l) / 4u;
            let nout = layer_out(l);
            let first = block_offset(l);
            if e >= first && e < first + (round4(nout) / 4u) * nin4 {
                let o = 4u * ((e - first) / nin4);
                let w = slot_base + weight_offset(l) / 4u + (e - first) % nin4;
                for (var c = 0u; c < 4u; c++) {
                    if o + c < nout { slots[w + (o + c) * nin4] = wacc[j][c]; }
                }
            }
        }
    }
    for (var j = 0u; j < B_PER_INV; j++) {
        let e = j * WG_SIZE + lid;
        for (var l = 0u; l < N_LAYERS; l++) {
            let first = bias_block_offset(l);
            if e >= first && e < first + round4(layer_out(l)) / 4u {
                slots[slot_base + bias_offset(l) / 4u + e - first] = bacc[j];
            }
        }
    }
}
