//! The one table of tensor names: the reference's own state_dict keys (spec section 6). The model's
//! walk (`model/walk.rs` and each struct's `walk`) addresses every weight through here, and so do the
//! training crate's exporter and the encoder.

use crate::config::FlowConfig;

/// `prefix.name`.
pub fn join(prefix: &str, name: &str) -> String {
    format!("{prefix}.{name}")
}

/// The head's top-level `Linear(vlm_dim -> cond_dim)` projection of the pooled VLM features (`cond_proj.*`).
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

/// A Permutation's forward index buffer (`x <- x[:, perm]`).
pub const PERM: &str = "perm";
/// A Permutation's inverse index buffer (`argsort(perm)`).
pub const INV_PERM: &str = "inv_perm";

/// `InvertiblePLU`'s diagonal of U, `[F]` (raw, sign free; the log-det is `sum log|s|`).
pub const PLU_S: &str = "s";
/// `InvertiblePLU`'s `[F, F]` upper factor (only the strict upper triangle is used).
pub const PLU_U: &str = "U";
/// `InvertiblePLU`'s `[F, F]` lower factor (only the strict lower triangle is used, with a unit diagonal).
pub const PLU_L: &str = "L";
/// `InvertiblePLU`'s frozen `[F, F]` permutation matrix P.
pub const PLU_P: &str = "P";
/// `InvertiblePLU`'s frozen `[F, F]` inverse permutation matrix (`P^T`).
pub const PLU_P_INV: &str = "P_inv";

/// The MLP conditioner's two networks, in the reference's attribute names.
pub const MLP_NETS: [&str; 2] = ["scale_net", "shift_net"];
/// `nn.Sequential` indices of the three Linear layers and two LayerNorms inside an MLP net (`net.{i}`).
pub const MLP_LINEAR_IDX: [usize; 3] = [0, 3, 6];
/// `nn.Sequential` indices of the two LayerNorms inside an MLP net (`net.{i}`).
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

/// A sub-block's self-attention over the x1 tokens (`nn.MultiheadAttention`).
pub const SELF_ATTN: &str = "self_attn";
/// A sub-block's cross-attention to the single conditioning key/value.
pub const CROSS_ATTN: &str = "cross_attn";
/// A sub-block's pre-LN before the self-attention.
pub const NORM1: &str = "norm1";
/// A sub-block's pre-LN before the cross-attention.
pub const NORM2: &str = "norm2";
/// The sub-block's projection of c to the key/value width (also the Transformer block's unused one).
pub const SUB_COND_PROJ: &str = "cond_proj";
/// The Transformer coupling's per-token `Linear(D -> h)` input projection.
pub const INPUT_PROJ: &str = "input_proj";
/// The Transformer coupling's final LayerNorm before the two heads.
pub const NORM3: &str = "norm3";

/// The Transformer's two output heads (`Linear(h, 2h) -> GELU -> Dropout -> Linear(2h, D)`).
pub const TRANS_HEADS: [&str; 2] = ["ff_mult", "ff_shift"];
/// `nn.Sequential` indices of the two Linear layers inside a Transformer head (`{head}.{i}`).
pub const TRANS_HEAD_LINEAR_IDX: [usize; 2] = [0, 3];

/// The observation encoder of our own models: `encoder.task_embedding.weight`, `encoder.net.{2i}`.
pub const ENCODER: &str = "encoder";
/// The encoder's task-embedding table, relative to [`ENCODER`].
pub const TASK_EMBEDDING: &str = "task_embedding.weight";

/// Metadata keys of our own format.
pub mod meta {
    /// The format version of a `nina/1` file (value [`FORMAT_VERSION`]).
    pub const FORMAT: &str = "nina.format";
    /// The flow's hyperparameters as a JSON `FlowConfig`; absent in a reference state_dict.
    pub const CONFIG: &str = "nina.config";
    /// Optional JSON `{"low": [D], "high": [D]}` mapping actions in [-1, 1] back to task units.
    pub const ACTION_STATS: &str = "nina.action_stats";
    /// Optional JSON description of the observation encoder whose tensors are `encoder.*`.
    pub const ENCODER: &str = "nina.encoder";
    /// Optional JSON model card (name, data, training, metrics, notes).
    pub const MODEL_CARD: &str = "nina.model_card";
    /// Optional free text saying where the weights came from.
    pub const SOURCE: &str = "nina.source";
    /// The policy kind: absent or `nina` for NinA flows, `flower` or `mse` for nina-train's baselines.
    pub const KIND: &str = "nina.kind";
    /// The only [`FORMAT`] value this runtime reads and the one it writes.
    pub const FORMAT_VERSION: &str = "1";
}
