//! The one table of tensor names: the reference's own state_dict keys (spec section 6). The model's
//! walk (`model/walk.rs` and each struct's `walk`) addresses every weight through here, and so do the
//! training crate's exporter and the encoder.

use crate::config::FlowConfig;

/// `prefix.name`.
pub fn join(prefix: &str, name: &str) -> String {
    format!("{prefix}.{name}")
}

pub const COND_PROJ: &str = "cond_proj";

/// `nf.layers.{i}` of the Permutation of flow step `step`.
pub fn perm_layer(cfg: &FlowConfig, step: usize) -> String {
    format!("nf.layers.{}", cfg.modules_per_step() * step)
}

/// `nf.layers.{i}` of the affine coupling of flow step `step`.
pub fn coupling_layer(cfg: &FlowConfig, step: usize) -> String {
    format!("nf.layers.{}", cfg.modules_per_step() * step + 1)
}

/// `nf.layers.{i}` of the PLU layer of flow step `step` (only with `use_plu`).
pub fn plu_layer(cfg: &FlowConfig, step: usize) -> String {
    format!("nf.layers.{}", cfg.modules_per_step() * step + 2)
}

/// A Permutation's two index buffers.
pub const PERM: &str = "perm";
pub const INV_PERM: &str = "inv_perm";

/// `InvertiblePLU`'s parameters (s, U, L) and frozen buffers (P, P_inv).
pub const PLU_S: &str = "s";
pub const PLU_U: &str = "U";
pub const PLU_L: &str = "L";
pub const PLU_P: &str = "P";
pub const PLU_P_INV: &str = "P_inv";

/// The MLP conditioner's two networks, in the reference's attribute names.
pub const MLP_NETS: [&str; 2] = ["scale_net", "shift_net"];
/// `nn.Sequential` indices of the three Linear layers and two LayerNorms inside an MLP net (`net.{i}`).
pub const MLP_LINEAR_IDX: [usize; 3] = [0, 3, 6];
pub const MLP_NORM_IDX: [usize; 2] = [1, 4];

/// `{net}.net.{i}`: a layer of an MLP net's `nn.Sequential`.
pub fn mlp_layer(net: &str, i: usize) -> String {
    format!("{net}.net.{i}")
}

/// The Transformer coupling's prefix (`nf.layers.{i}.net`).
pub fn trans_net(cfg: &FlowConfig, step: usize) -> String {
    format!("{}.net", coupling_layer(cfg, step))
}

/// `{net}.subblocks.{j}`.
pub fn subblock(net: &str, j: usize) -> String {
    format!("{net}.subblocks.{j}")
}

/// A sub-block's modules.
pub const SELF_ATTN: &str = "self_attn";
pub const CROSS_ATTN: &str = "cross_attn";
pub const NORM1: &str = "norm1";
pub const NORM2: &str = "norm2";
/// The sub-block's projection of c to the key/value width (also the Transformer block's unused one).
pub const SUB_COND_PROJ: &str = "cond_proj";
/// The Transformer coupling's own modules.
pub const INPUT_PROJ: &str = "input_proj";
pub const NORM3: &str = "norm3";

/// The Transformer's two output heads (`Linear(h, 2h) -> GELU -> Dropout -> Linear(2h, D)`).
pub const TRANS_HEADS: [&str; 2] = ["ff_mult", "ff_shift"];
pub const TRANS_HEAD_LINEAR_IDX: [usize; 2] = [0, 3];

/// The observation encoder of our own models: `encoder.task_embedding.weight`, `encoder.net.{2i}`.
pub const ENCODER: &str = "encoder";
pub const TASK_EMBEDDING: &str = "task_embedding.weight";

/// Metadata keys of our own format.
pub mod meta {
    pub const FORMAT: &str = "nina.format";
    pub const CONFIG: &str = "nina.config";
    pub const ACTION_STATS: &str = "nina.action_stats";
    pub const ENCODER: &str = "nina.encoder";
    pub const MODEL_CARD: &str = "nina.model_card";
    pub const SOURCE: &str = "nina.source";
    /// The policy kind: absent or `nina` for NinA flows, `flower` or `mse` for nina-train's baselines.
    pub const KIND: &str = "nina.kind";
    pub const FORMAT_VERSION: &str = "1";
}
