// trans_common.wgsl: the second prelude of the four Transformer kernels (trans_embed, trans_ln_linear,
// trans_attn, trans_out), prepended after common.wgsl (WGSL has no #include): their per-dispatch
// uniform and the two bindings every one of them has.
// Bindings (group 0): 0 params (uniform, dynamic offset: one StepParams per dispatch), 1 w (the
//   kernel's packed weights, read-only). Each kernel declares its own bindings from 2 on.
// Host: StepParams in runtime/src/exec/wgsl/trans.rs, field for field (runtime/tests/wgsl.rs checks
//   the names, order and size against this struct).

struct Params {
    n_obs: u32,
    n_samples: u32,
    rows: u32,
    // Coupling k and its sub-block j of this dispatch.
    k: u32,
    j: u32,
    // 1 on the flow's first (resp. last) step, where the kernel reads the input (resp. writes the
    // output) instead of the running state.
    first: u32,
    last: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> w: array<f32>;
