// Fused MLP, portable kernels (any adapter): forward and backward, one dispatch per pass.
// Each invocation owns one row; layer weights are staged into workgroup memory in tiles of
// whole rows, and each invocation accumulates four outputs at a time in vec4 registers.
// Layout and bindings: mlp_layout.wgsl. Host constants of this file: WG (forward rows per
// workgroup), WGB (backward rows per tile), TILE_V4 (weight tile, in vec4s).
#import mlp_layout

var<workgroup> wtile: array<vec4<f32>, TILE_V4>;

// Rows of layer l's weights that fit one tile (a multiple of 4, at most the padded width).
fn rows_per_tile(l: u32) -> u32 {
    return min(round4(layer_out(l)), (TILE_V4 / (layer_in(l) / 4u)) & ~3u);
}
// Cooperatively copies rows [r0, r0 + nr) of layer l's weights into the tile (rows past
// the layer's width are zero). Must be called by the whole workgroup.
fn stage_rows(l: u32, r0: u32, nr: u32, lid: u32, group_size: u32) {
    let nin4 = layer_in(l) / 4u;
    let w4 = weight_offset(l) / 4u;
    let nout = layer_out(l);
    workgroupBarrier();
    for (var k = lid; k < nr * nin4; k += group_size) {
        let r = r0 + k / nin4;
        var w = vec4<f32>(0.0);
        if r < nout { w = params[w4 + r * nin4 + k % nin4]; }
        wtile[k] = w;
    }
    workgroupBarrier();
}

// y = act(W_l x + b_l) for this invocation's row; ReLU on all but the last layer. Callers
// pass the layer's widths as compile-time constants so that, once inlined, every loop has a
// constant trip count and the private arrays can live in registers.
fn dense_layer(l: u32, nin: u32, nout: u32, lid: u32, group_size: u32, x: ptr<function, array<vec4<f32>, MAXV>>,
               y: ptr<function, array<vec4<f32>, MAXV>>) {
    let nin4 = nin / 4u;
    let nout_pad = round4(nout);
    let rpt = min(nout_pad, (TILE_V4 / nin4) & ~3u);
    let b4 = bias_offset(l) / 4u;
    for (var r0 = 0u; r0 < nout_pad; r0 += rpt) {
        let nr = min(rpt, nout_pad - r0);
        stage_rows(l, r0, nr, lid, group_size);
        for (var rr = 0u; rr < nr; rr += 4u) {
            var a0 = vec4<f32>(0.0);
            var a1 = vec4<f32>(0.0);
            var a2 = vec4<f32>(0.0);
            var a3 = vec4<f32>(0.0);
            for (var i = 0u; i < nin4; i++) {
                let xi = (*x)[i];
                a0 += wtile[rr * nin4 + i] * xi;
                a1 += wtile[(rr + 1u) * nin4 + i] * xi;
                a2 += wtile[(rr + 2u) * nin4 + i] * xi;
                a3 += wtile[(rr + 3u) * nin4 + i] * xi;
            }
            let o = r0 + rr;
            let keep = vec4<u32>(o, o + 1u, o + 2u, o + 3u) < vec4<u32>(nout);
            var s = vec4<f32>(hsum(a0), hsum(a1), hsum(a2), hsum(a3)) + select(vec4<f32>(0.0), params[b4 + o / 4u], keep);
            if l + 1u < N_LAYERS { s = max(s, vec4<f32>(0.0)); }
            (*y)[o / 4u] = s;
        }
    }
}

fn copy4(n4: u32, src: ptr<function, array<vec4<f32>, MAXV>>, dst: ptr<function, array<vec4<f32>, MAXV>>) {
    for (var i = 0u; i < n4; i++) { (*dst)[i] = (*src)[i]; }
}

fn load_input_row(row: u32, valid: bool, x: ptr<function, array<vec4<f32>, MAXV>>) {
    let base = row * P.in_stride + P.in_offset;
#ifdef ENCODED_INPUT
    encode_input(base, valid, x);
#else
    for (var i = 0u; i < IN_DIM / 4u; i++) {
        var v = vec4<f32>(0.0);
        if valid {
            let b = base + 4u * i;
            v = vec4<f32>(input[b], input[b + 1u], input[b + 2u], input[b + 3u]);
        }
        (*x)[i] = v;
    }
#endif
}

@compute @workgroup_size(WG)
fn forward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = (wid.x + wid.y * nwg.x) * WG + lid;
    let valid = row < P.n_rows;
    var x: array<vec4<f32>, MAXV>;
    var y: array<vec4<f32>, MAXV>;
    load_input_row(row, valid, &x);
    dense_layer(0u, IN_DIM, HIDDEN, lid, WG, &x, &y);
    copy4(HIDDEN / 4u, &y, &x);
    for (var l = 1u; l + 1u < N_LAYERS; l++) {
        dense_layer(l, HIDDEN, HIDDEN, lid, WG, &x, &y);
        copy4(HIDDEN / 4u, &y, &x);
    }
    dense_layer(N_LAYERS - 1u, HIDDEN, OUT_DIM, lid, WG, &x, &y);
    copy4(OUT_V4, &y, &x);
    if valid {
        let base = row * P.out_stride + P.out_offset;
        for (var o = 0u; o < OUT_DIM; o++) { output[base + o] = x[o / 4u][o % 4u]; }
    }
}

var<workgroup> stage_g: array<vec4<f32>, WGB * GMAXV>;  // d loss / d layer output, per row
var<workgroup> stage_x: array<vec4<f32>, WGB * MAXV>;   // layer input, per row

@compute @workgroup_size(WGB)
fn backward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let slot = wid.x + wid.y * nwg.x;
    let n_groups = nwg.x * nwg.y;
    let n_tiles = (P.n_rows + WGB - 1u) / WGB;
    let slot_base = slot * P.n_params_v4;
    for (var tile = slot; tile < n_tiles; tile += n_groups) {
        let row = tile * WGB + lid;
        let valid = row < P.n_rows;

        // Recompute the forward pass, keeping every layer's input.
        var acts: array<vec4<f32>, ACT_V4>;
        var x: array<vec4<f32>, MAXV>;
        var y: array<vec4<f32>, MAXV>;
        load_input_row(row, valid, &x);
        for (var i = 0u; i < IN_DIM / 4u; i++) { acts[i] = x[i]; }
        dense_layer(0u, IN_DIM, HIDDEN, lid, WGB, &x, &y);
        for (var l = 1u; l < N_LAYERS; l++) {
            for (var i = 0u; i < HIDDEN / 4u; i++) { x[i] = y[i]; acts[act_offset(l) + i] = y[i]; }
            if l + 1u < N_LAYERS { dense_layer(l, HIDDEN, HIDDEN, lid, WGB, &x, &y); }
        }

        var g: array<vec4<f32>, GMAXV>;
        let gbase = row * P.out_stride + P.out_offset;
        for (var o = 0u; o < OUT_V4 * 4u; o++) {
            var v = 0.0;
            if valid && o < OUT_DIM { v = grad_output[gbase + o]; }
            g[o / 4u][o % 4u] = v;
        }

        for (var step = 0u; step < N_LAYERS; step++) {
            let l = N_LAYERS - 1u - step;
            let nin4 = layer_in(l) / 4u;
            let nout = layer_out(l);
            let nout4 = round4(nout) / 4u;
            let a0 = act_offset(l);

            // Weight and bias gradients of this tile, added into this workgroup's slot.
            workgroupBarrier();
            for (var v = 0u; v < nout4; v++) { stage_g[lid * GMAXV + v] = g[v]; }
            for (var v = 0u; v < nin4; v++) { stage_x[lid * MAXV + v] = acts[a0 + v]; }
            workgroupBarrier();
            // Each invocation owns 4x4 blocks (4 outputs x one vec4 of inputs): per row it
            // loads one vec4 of g and one of x for 16 multiply-adds.
            let n_blocks = nout4 * nin4;
            let w4 = slot_base + weight_offset(l) / 4u;
            let b4 = slot_base + bias_offset(l) / 4u;
            for (var e = lid; e < n_blocks + nout4; e += WGB) {
                if e < n_blocks {
                    let o4 = e / nin4;
                    let i = e % nin4;
                    var acc0 = vec4<f32>(0.0);
                    var acc1 = vec4<f32>(0.0);
                    var acc2 = vec4<f32>(0.0);
                    var acc3 = vec4<f32>(0.0);
                    for (var s = 0u; s < WGB; s++) {
                        let gv = stage_g[s * GMAXV + o4];
                        let xv = stage_x[s * MAXV + i];
                        acc0 += gv.x * xv;
                        acc1 += gv.y * xv;
                        acc2 += gv.z * xv;
                        acc3 += gv.w * xv;
                    }
                    // Row o of W starts at o * nin4 vec4s; rows past the layer's width are padding.
                    let o = 4u * o4;
                    slots[w4 + o * nin4 + i] += acc0;
                    if o + 1u < nout { slots[w4 + (o + 1u) * nin4 + i] += acc1; }
                    if o + 2u < nout { slots[w4 + (o + 2u) * nin4 + i] += acc2; }
                    if o + 3u < nout { slots[w4 + (o + 3u) * nin4 + i] += acc3; }
                } else {
                    let v = e - n_blocks;
                    var acc = vec4<f32>(0.0);
                    for (var s = 0u; s < WGB; s++) { acc += stage_g[s * GMAXV + v]; }
                    slots[b4 + v] += acc;
                }
            }

            // Input gradient: W^T g, through the ReLU that produced this layer's input.
            if l > 0u || P.input_grad_v4 != 0u {
                var gin: array<vec4<f32>, MAXV>;
                for (var i = 0u; i < nin4; i++) { gin[i] = vec4<f32>(0.0); }
                let rpt = rows_per_tile(l);
                let nout_pad = nout4 * 4u;
                for (var r0 = 0u; r0 < nout_pad; r0 += rpt) {
                    let nr = min(rpt, nout_pad - r0);
                    stage_rows(l, r0, nr, lid, WGB);
                    for (var r = 0u; r < nr; r++) {
                        let o = r0 + r;
                        let go = g[o / 4u][o % 4u];
                        if go != 0.0 {
                            for (var i = 0u; i < nin4; i++) { gin[i] += go * wtile[r * nin4 + i]; }
                        }
                    }
                }
                if l > 0u {
                    for (var i = 0u; i < nin4; i++) {
                        g[i] = select(vec4<f32>(0.0), gin[i], acts[a0 + i] > vec4<f32>(0.0));
                    }
                } else if valid {
                    let ib = row * P.gin_stride + P.gin_offset;
                    for (var i = 0u; i < min(IN_DIM, 4u * P.input_grad_v4); i++) { grad_input[ib + i] = gin[i / 4u][i % 4u]; }
                }
            }
        }
    }
}

// grad_params += sum over slots. One invocation per vec4 of parameters.
@compute @workgroup_size(64)
fn reduce_slots(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_index(gid, nwg, 64u);
    if p >= P.n_params_v4 { return; }
    var acc = vec4<f32>(0.0);
    for (var s = 0u; s < P.n_slots; s++) { acc += slots[s * P.n_params_v4 + p]; }
    grad_params[p] += acc;
}
