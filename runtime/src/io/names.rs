//! The one table of tensor names: the reference's own state_dict keys (spec section 6).
//! Every loader and writer in the runtime and the training crate addresses weights through here.

use crate::config::FlowConfig;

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

/// The MLP conditioner's two networks, in the reference's attribute names.
pub const MLP_NETS: [&str; 2] = ["scale_net", "shift_net"];
/// `nn.Sequential` indices of the three Linear layers and two LayerNorms inside an MLP net.
pub const MLP_LINEAR_IDX: [usize; 3] = [0, 3, 6];
pub const MLP_NORM_IDX: [usize; 2] = [1, 4];

/// The Transformer coupling's prefix (`nf.layers.{i}.net`).
pub fn trans_net(cfg: &FlowConfig, step: usize) -> String {
    format!("{}.net", coupling_layer(cfg, step))
}

/// The Transformer's two output heads (`Linear(h, 2h) -> GELU -> Dropout -> Linear(2h, 7)`).
pub const TRANS_HEADS: [&str; 2] = ["ff_mult", "ff_shift"];
pub const TRANS_HEAD_LINEAR_IDX: [usize; 2] = [0, 3];

pub fn join(prefix: &str, name: &str) -> String {
    format!("{prefix}.{name}")
}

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
