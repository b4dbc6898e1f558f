//! What a loaded policy is, beside its rules, and its one description: below the loader (which fills it
//! in) and the `Policy` that holds it.

use crate::config::FlowConfig;
use crate::io::PolicyKind;
use crate::model::NinaModel;

/// What a loaded policy is, beside its rules: for `nina info`, the server's `metadata` and the
/// bindings' properties.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PolicyInfo {
    /// NinA flow, FLOWER or MSE head.
    pub kind: PolicyKind,
    /// Parameters of the head (with the encoder for NinA models, as `nina info` counts).
    pub params: usize,
    /// Trainable parameters (NinA: without the frozen PLU P / P_inv).
    pub trainable_params: Option<usize>,
    /// Parameters of the observation encoder (0 without one).
    pub encoder_params: usize,
    /// `nina/1`, `reference state_dict + config.json`, `in memory`.
    pub format: String,
    /// Number of tensors in the file (0 for baselines and in-memory models).
    pub tensors: usize,
    /// Tensors in the file no part of the model reads (e.g. `vlm.*` of a full checkpoint).
    pub unused_tensors: Vec<String>,
    /// The raw `nina.action_stats` JSON, if any.
    pub action_stats: Option<serde_json::Value>,
    /// The `nina.model_card` JSON, if any.
    pub model_card: Option<serde_json::Value>,
    /// The `nina.source` text, if any.
    pub source: Option<String>,
}

impl PolicyInfo {
    /// What a NinA model is: its parameter counts, format, tensors and metadata.
    pub fn of_model(m: &NinaModel) -> Self {
        let (all, trainable) = m.param_counts();
        PolicyInfo {
            kind: PolicyKind::Nina,
            params: all,
            trainable_params: Some(trainable),
            encoder_params: m.encoder.as_ref().map_or(0, |e| e.n_params()),
            format: m.meta.format.as_str().to_string(),
            tensors: m.meta.tensor_count,
            unused_tensors: m.meta.unused_tensors.clone(),
            action_stats: m.meta.action_stats.clone(),
            model_card: m.meta.model_card.clone(),
            source: m.meta.source.clone(),
        }
    }

    /// What a trained baseline file (FLOWER, MSE) is.
    #[cfg(feature = "burn")]
    pub fn of_baseline(b: &crate::baseline::BaselineFile) -> Self {
        PolicyInfo {
            kind: b.kind.policy_kind(),
            params: b.head_params(),
            trainable_params: None,
            encoder_params: b.encoder_params(),
            format: crate::model::ModelFormat::Nina.as_str().to_string(),
            tensors: 0,
            unused_tensors: Vec::new(),
            action_stats: b.action_stats.clone(),
            model_card: b.model_card.clone(),
            source: None,
        }
    }

    /// The one description of a policy every front end starts from (`nina info --json`, the server's
    /// metadata, the Python package's `info`): these fields under their own names, with the head's
    /// config and its encoder's description beside them. A front end adds what only it knows (the
    /// file's name, the backend, its limits).
    pub fn describe(
        &self,
        config: &FlowConfig,
        encoder: Option<&crate::model::encoder::EncoderConfig>,
    ) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("a PolicyInfo serialises");
        v["config"] = serde_json::to_value(config).expect("a FlowConfig serialises");
        v["encoder"] = serde_json::to_value(encoder).expect("an EncoderConfig serialises");
        v
    }
}
