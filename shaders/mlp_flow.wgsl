// mlp_flow.wgsl: the whole NinA-MLP flow for one chunk per workgroup, in either direction
// (FORWARD = false: sampling, z -> x; FORWARD = true: density, x -> z; two pipelines from this file).
// Inverse, for k = K-1 .. 0: x <- x W_k^-1 (PLU, W^-1 computed once at load); coupling inverse
//   a = [x1 Wx + ctx_k] (both nets' first layers, fused) -> LN -> GELU -> Linear -> LN -> GELU ->
//   Linear gives s = tanh(.) (scale net) and t (shift net); x2 <- (x2 - t) exp(-s);
//   then x <- x[inv_perm_k]. Forward, for k = 0 .. K-1: x <- x[perm_k]; x2 <- x2 exp(s) + t;
//   x <- x W_k. Activations stay in workgroup memory, workgroupBarrier between layers.
// Also accumulates log p(x) = log N(z) + sum of the forward log-dets (sum s + log|det W|).
// Bindings (group 0): 0 params (uniform: n_obs, n_samples, rows), 1 w (per-coupling blocks of
//   BLK floats, layout below, then the K PLU log-dets), 2 idx (inv_perm [K][F] then perm [K][F],
//   u32), 3 ctx [n_obs][K][2H] (from context.wgsl), 4 input [rows][F] (z, or x when FORWARD),
//   5 output [rows][F], 6 log_prob [rows].
// Workgroups: (rows, 1, 1), WG invocations each (WG >= 2H is fastest; any WG works).
// Memory: 3F + 4H floats of workgroup memory (466 for the paper's model, far under 16 KB).
// CPU reference: MlpStep::inverse and MlpStep::forward (runtime/src/exec/cpu/mlp.rs).
// Block layout (all matrices [in][out]): WX [HALF][2H] | N1G [2H] | N1B [2H] | W3 [2][H][H] |
//   B3 [2H] | N4G [2H] | N4B [2H] | W6 [2][H][HALF] | B6 [2][HALF] | WINV [F][F] | WFWD [F][F]
//   (the last two with PLU only).

// @constants (rewritten by the host for each model; defaults: the paper's NinA-MLP)
const K: u32 = 28u;
const H: u32 = 64u;
const HALF: u32 = 35u;
const F: u32 = 70u;
const WG: u32 = 128u;
const PLU: bool = true;
const FORWARD: bool = false;
const OFF_WX: u32 = 0u;
const OFF_N1G: u32 = 4480u;
const OFF_N1B: u32 = 4608u;
const OFF_W3: u32 = 4736u;
const OFF_B3: u32 = 12928u;
const OFF_N4G: u32 = 13056u;
const OFF_N4B: u32 = 13184u;
const OFF_W6: u32 = 13312u;
const OFF_B6: u32 = 17792u;
const OFF_WINV: u32 = 17862u;
const OFF_WFWD: u32 = 22762u;
const BLK: u32 = 27662u;
const OFF_PLD: u32 = 774536u;
const LN_EPS: f32 = 1e-5;
// @end-constants

struct Params {
    n_obs: u32,
    n_samples: u32,
    rows: u32,
    step: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> w: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read> ctx: array<f32>;
@group(0) @binding(4) var<storage, read> xin: array<f32>;
@group(0) @binding(5) var<storage, read_write> xout: array<f32>;
@group(0) @binding(6) var<storage, read_write> log_prob: array<f32>;

var<workgroup> x: array<f32, F>;
var<workgroup> tmp: array<f32, F>;
var<workgroup> a: array<f32, 2 * H>;
var<workgroup> b: array<f32, 2 * H>;
var<workgroup> st: array<f32, F>;
var<workgroup> ld: f32;

// GELU(LayerNorm(a)) at element o (net o / H normalised over its H values), gamma/beta at blk + og/ob.
fn ln_gelu_a(o: u32, blk: u32, og: u32, ob: u32) -> f32 {
    let base = (o / H) * H;
    var mean = 0.0;
    for (var i = 0u; i < H; i++) { mean += a[base + i]; }
    mean /= f32(H);
    var var_ = 0.0;
    for (var i = 0u; i < H; i++) { let d = a[base + i] - mean; var_ += d * d; }
    var_ /= f32(H);
    let y = (a[o] - mean) / sqrt(var_ + LN_EPS) * w[blk + og + o] + w[blk + ob + o];
    return gelu(y);
}

// x <- x M for the F x F matrix at w[off].
fn mat_f(off: u32, lid: u32) {
    for (var j = lid; j < F; j += WG) {
        var acc = 0.0;
        for (var i = 0u; i < F; i++) { acc += x[i] * w[off + i * F + j]; }
        tmp[j] = acc;
    }
    workgroupBarrier();
    for (var j = lid; j < F; j += WG) { x[j] = tmp[j]; }
    workgroupBarrier();
}

// x <- x[idx[off + j]].
fn permute(off: u32, lid: u32) {
    for (var j = lid; j < F; j += WG) { tmp[j] = x[idx[off + j]]; }
    workgroupBarrier();
    for (var j = lid; j < F; j += WG) { x[j] = tmp[j]; }
    workgroupBarrier();
}

// s (first HALF entries of st, tanh applied) and t (last HALF) of coupling k from x1.
fn conditioner(k: u32, obs: u32, lid: u32) {
    let blk = k * BLK;
    // First layer of both nets: x1 Wx + ctx (ctx includes the biases).
    for (var o = lid; o < 2u * H; o += WG) {
        var acc = ctx[(obs * K + k) * 2u * H + o];
        for (var i = 0u; i < HALF; i++) { acc += x[i] * w[blk + OFF_WX + i * 2u * H + o]; }
        a[o] = acc;
    }
    workgroupBarrier();
    for (var o = lid; o < 2u * H; o += WG) { b[o] = ln_gelu_a(o, blk, OFF_N1G, OFF_N1B); }
    workgroupBarrier();
    for (var o = lid; o < 2u * H; o += WG) {
        let net = o / H;
        let q = o % H;
        var acc = w[blk + OFF_B3 + o];
        for (var i = 0u; i < H; i++) { acc += b[net * H + i] * w[blk + OFF_W3 + (net * H + i) * H + q]; }
        a[o] = acc;
    }
    workgroupBarrier();
    for (var o = lid; o < 2u * H; o += WG) { b[o] = ln_gelu_a(o, blk, OFF_N4G, OFF_N4B); }
    workgroupBarrier();
    for (var o = lid; o < F; o += WG) {
        let net = o / HALF;
        let q = o % HALF;
        var acc = w[blk + OFF_B6 + o];
        for (var i = 0u; i < H; i++) { acc += b[net * H + i] * w[blk + OFF_W6 + (net * H + i) * HALF + q]; }
        st[o] = select(acc, safe_tanh(acc), net == 0u);
    }
    workgroupBarrier();
}

// The affine update of x2 and the step's log-det.
fn couple(k: u32, lid: u32) {
    for (var j = lid; j < HALF; j += WG) {
        if (FORWARD) {
            x[HALF + j] = x[HALF + j] * safe_exp(st[j]) + st[HALF + j];
        } else {
            x[HALF + j] = (x[HALF + j] - st[HALF + j]) * safe_exp(-st[j]);
        }
    }
    if (lid == 0u) {
        var s = 0.0;
        for (var j = 0u; j < HALF; j++) { s += st[j]; }
        ld += s;
        if (PLU) { ld += w[OFF_PLD + k]; }
    }
    workgroupBarrier();
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.x;
    if (row >= params.rows) {
        return;
    }
    let obs = row / params.n_samples;
    for (var j = lid; j < F; j += WG) {
        x[j] = xin[row * F + j];
    }
    if (lid == 0u) {
        ld = 0.0;
    }
    workgroupBarrier();
    for (var kk = 0u; kk < K; kk++) {
        if (FORWARD) {
            let k = kk;
            permute(K * F + k * F, lid);
            conditioner(k, obs, lid);
            couple(k, lid);
            if (PLU) { mat_f(k * BLK + OFF_WFWD, lid); }
        } else {
            let k = K - 1u - kk;
            if (PLU) { mat_f(k * BLK + OFF_WINV, lid); }
            conditioner(k, obs, lid);
            couple(k, lid);
            permute(k * F, lid);
        }
    }
    for (var j = lid; j < F; j += WG) {
        xout[row * F + j] = x[j];
    }
    if (lid == 0u) {
        // log N of the latent end: z is the input when sampling, the output when FORWARD.
        var sq = 0.0;
        for (var j = 0u; j < F; j++) {
            let v = select(xin[row * F + j], x[j], FORWARD);
            sq += v * v;
        }
        log_prob[row] = ld - 0.5 * (sq + f32(F) * 1.8378770664093453);
    }
}
