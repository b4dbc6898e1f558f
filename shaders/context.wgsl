// context.wgsl: everything that depends only on the observation, for every coupling at once.
//   c = cond_proj(h)                      (V -> C)
//   ctx[o] = b[o] + sum_i c[i] * M[i][o]  (C -> NCTX), one output per invocation
// NinA-MLP: NCTX = K * 2H, M = the conditioning columns of every coupling's first layer (scale and
//   shift nets fused, biases included).
// NinA-Transformer: NCTX = K * N * H, M = out_proj * v_proj * cond_proj of every sub-block's
//   cross-attention, folded at load (single-key attention is exactly that affine map).
// Bindings (group 0): 0 params (uniform: n_obs), 1 wp = cond_proj^T [V][C] then bias [C],
//   2 m = M [C][NCTX] then bias [NCTX], 3 h [n_obs][V], 4 ctx out [n_obs][NCTX].
// Workgroups: (ceil(NCTX / WG), n_obs); WG invocations. Each workgroup recomputes c for its
//   observation into workgroup memory (C floats), then writes WG outputs.
// CPU reference: Plan::context (runtime/src/exec/cpu/mod.rs; `CpuExec::context_values` for one
//   observation), held to this kernel by runtime/tests/kernels.rs.

// @constants (rewritten by the host for each model; defaults: the paper's NinA-MLP)
const V: u32 = 1024u;
const C: u32 = 256u;
const NCTX: u32 = 3584u;
const WG: u32 = 256u;
// @end-constants

struct Params {
    n_obs: u32,
    n_samples: u32,
    rows: u32,
    step: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> wp: array<f32>;
@group(0) @binding(2) var<storage, read> m: array<f32>;
@group(0) @binding(3) var<storage, read> h: array<f32>;
@group(0) @binding(4) var<storage, read_write> ctx: array<f32>;

var<workgroup> c: array<f32, C>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let obs = wid.y;
    if (obs >= params.n_obs) {
        return;
    }
    for (var j = lid; j < C; j += WG) {
        var acc = wp[V * C + j];
        for (var i = 0u; i < V; i++) {
            acc += h[obs * V + i] * wp[i * C + j];
        }
        c[j] = acc;
    }
    workgroupBarrier();
    let o = wid.x * WG + lid;
    if (o < NCTX) {
        var acc = m[C * NCTX + o];
        for (var i = 0u; i < C; i++) {
            acc += c[i] * m[i * NCTX + o];
        }
        ctx[obs * NCTX + o] = acc;
    }
}
