//! The WGSL sources of `shaders/` (compiled in with include_str!) and their specialisation: each
//! kernel declares its shapes in a `// @constants` ... `// @end-constants` block of `const`s (the
//! paper's sizes by default, so every file is valid WGSL as it stands); the host rewrites that block
//! for the loaded model. Every constant must be given, and no other, so host and shader cannot drift.

use crate::error::{NinaError, Result};

/// `common.wgsl`: the prelude of shared functions (finite tanh, GELU, ...) prepended to every kernel.
pub const COMMON: &str = include_str!("../../../shaders/common.wgsl");
/// The Transformer kernels' second prelude: their uniform `Params` and bindings 0 and 1.
pub const TRANS_COMMON: &str = include_str!("../../../shaders/trans_common.wgsl");
/// `context.wgsl`: c = cond_proj(h), then every coupling's per-observation context term.
pub const CONTEXT: &str = include_str!("../../../shaders/context.wgsl");
/// `mlp_flow.wgsl`: the whole NinA-MLP flow, one chunk per workgroup, in either direction.
pub const MLP_FLOW: &str = include_str!("../../../shaders/mlp_flow.wgsl");
/// `trans_embed.wgsl`: the start of a Transformer coupling step (PLU inverse or permutation, then `input_proj`).
pub const TRANS_EMBED: &str = include_str!("../../../shaders/trans_embed.wgsl");
/// `trans_ln_linear.wgsl`: LayerNorm then one Linear on the x1 tokens (the qkv and ffn pipelines).
pub const TRANS_LN_LINEAR: &str = include_str!("../../../shaders/trans_ln_linear.wgsl");
/// `trans_attn.wgsl`: a sub-block's self-attention, `out_proj`, residual and the folded cross-attention bias.
pub const TRANS_ATTN: &str = include_str!("../../../shaders/trans_attn.wgsl");
/// `trans_out.wgsl`: the end of a Transformer coupling step (heads' second layers, affine update, log-det, PLU or inverse permutation).
pub const TRANS_OUT: &str = include_str!("../../../shaders/trans_out.wgsl");
/// `probe.wgsl`: `y = x + 1`, the bare submit-and-readback round trip the kernels are measured against.
pub const PROBE: &str = include_str!("../../../shaders/probe.wgsl");

/// Every kernel file (name, source); `common.wgsl` is the prelude prepended to each of them, and
/// `trans_common.wgsl` the second one of each `trans_*` kernel ([`prelude`]).
pub const KERNELS: &[(&str, &str)] = &[
    ("context.wgsl", CONTEXT),
    ("mlp_flow.wgsl", MLP_FLOW),
    ("trans_embed.wgsl", TRANS_EMBED),
    ("trans_ln_linear.wgsl", TRANS_LN_LINEAR),
    ("trans_attn.wgsl", TRANS_ATTN),
    ("trans_out.wgsl", TRANS_OUT),
    ("probe.wgsl", PROBE),
];

const BEGIN: &str = "// @constants";
const END: &str = "// @end-constants";

/// A constant's WGSL literal.
pub enum Value {
    /// A `u32` constant, written `{v}u` (sizes, offsets).
    U32(usize),
    /// An `f32` constant (e.g. an epsilon).
    F32(f32),
    /// A `bool` constant (e.g. `FORWARD`, `GELU`).
    Bool(bool),
}

impl Value {
    fn literal(&self) -> (&'static str, String) {
        match self {
            Value::U32(v) => ("u32", format!("{v}u")),
            Value::F32(v) => ("f32", format!("{v:?}")),
            Value::Bool(v) => ("bool", v.to_string()),
        }
    }
}

/// The names declared in a kernel's constants block.
pub fn declared(name: &str, src: &str) -> Result<Vec<String>> {
    let (block, _, _) = split(name, src)?;
    Ok(block
        .lines()
        .filter_map(|l| l.trim().strip_prefix("const "))
        .filter_map(|l| l.split(':').next())
        .map(|n| n.trim().to_string())
        .collect())
}

fn split<'a>(name: &str, src: &'a str) -> Result<(&'a str, &'a str, &'a str)> {
    let err = |what: &str| NinaError::backend("wgsl", format!("{name}: {what}"));
    let b = src
        .find(BEGIN)
        .ok_or_else(|| err("no `// @constants` block"))?;
    let e = src
        .find(END)
        .ok_or_else(|| err("no `// @end-constants` line"))?;
    let body_start = b + src[b..].find('\n').map_or(src.len() - b, |n| n + 1);
    Ok((&src[body_start..e], &src[..b], &src[e..]))
}

/// The prelude plus `src` with its constants replaced by `values`.
pub fn specialize(name: &str, src: &str, values: &[(&str, Value)]) -> Result<String> {
    let want = declared(name, src)?;
    for w in &want {
        if !values.iter().any(|(n, _)| n == w) {
            return Err(NinaError::backend(
                "wgsl",
                format!("{name}: the host sets no value for `{w}`"),
            ));
        }
    }
    let mut block = String::from(BEGIN);
    block.push_str(" (specialised by the host)\n");
    for (n, v) in values {
        if !want.iter().any(|w| w == n) {
            return Err(NinaError::backend(
                "wgsl",
                format!("{name}: the kernel declares no constant `{n}`"),
            ));
        }
        let (ty, lit) = v.literal();
        block.push_str(&format!("const {n}: {ty} = {lit};\n"));
    }
    let (_, before, after) = split(name, src)?;
    Ok(format!("{}{before}{block}{after}", prelude(name)))
}

/// What the host prepends to kernel `name`: common.wgsl, and trans_common.wgsl for the Transformer
/// kernels (`trans_*.wgsl`).
pub fn prelude(name: &str) -> String {
    if name.starts_with("trans_") {
        format!("{COMMON}\n{TRANS_COMMON}\n")
    } else {
        format!("{COMMON}\n")
    }
}

/// Kernel `name`'s preludes plus `src` as written (the defaults), for validation.
pub fn with_prelude(name: &str, src: &str) -> String {
    format!("{}{src}", prelude(name))
}
