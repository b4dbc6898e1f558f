//! A `NinaModel` from a file and back: the reference's state_dict (with a separate `config.json`) in,
//! our own self-describing `nina/1` safetensors (config, action statistics, encoder and model card in
//! `__metadata__`) in and out. The file layer below (`crate::io`) reads and writes the tensors and
//! names; this is where they become a model. See `docs/formats.md`.

use super::encoder::{EncoderConfig, ObsEncoder};
use super::{ModelFormat, NinaModel};
use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use crate::io::names::meta;
use crate::io::tensors::{self, TensorFile};
use crate::io::{read_text, MAX_JSON_FILE_BYTES};
use std::collections::HashMap;
use std::path::Path;

/// The ways in and out: a path (`open`) or bytes (`from_bytes`) in, bytes or a path out. Everything
/// else that loads a model (the policy loader, the trainer's exporter) goes through these.
impl NinaModel {
    /// Loads a model from a file. The config comes from, in order: `config` (an explicit config.json),
    /// the file's own `nina.config` metadata, or a `config.json` beside the file.
    pub fn open(path: &Path, config: Option<&Path>) -> Result<NinaModel> {
        let f = TensorFile::open(path)?;
        Self::from_path_file(path, &f, config)
    }

    /// `open` for a file already opened from `path` (the policy loader reads its kind first).
    pub(crate) fn from_path_file(
        path: &Path,
        f: &TensorFile,
        config: Option<&Path>,
    ) -> Result<NinaModel> {
        let explicit = match config {
            Some(p) => Some(read_config(p)?),
            None => None,
        };
        if explicit.is_none() && !f.metadata().contains_key(meta::CONFIG) {
            let beside = path.with_file_name("config.json");
            if beside.exists() {
                return Self::from_file(f, Some(read_config(&beside)?));
            }
            return Err(NinaError::Model {
                file: f.label().to_string(),
                reason: format!(
                    "no config: the file has no `{}` metadata and there is no config.json beside it; pass --config CONFIG_JSON",
                    meta::CONFIG
                ),
            });
        }
        Self::from_file(f, explicit)
    }

    /// Loads a model from bytes (the browser's path); the config must be embedded unless given.
    pub fn from_bytes(
        label: &str,
        bytes: Vec<u8>,
        config: Option<FlowConfig>,
    ) -> Result<NinaModel> {
        let f = TensorFile::from_bytes(label, bytes)?;
        Self::from_file(&f, config)
    }

    /// Builds the model from an opened file; `config` overrides the embedded one.
    pub fn from_file(f: &TensorFile, config: Option<FlowConfig>) -> Result<NinaModel> {
        let md = f.metadata();
        let embedded = md.get(meta::CONFIG);
        let (config, format) = match (config, embedded) {
            (Some(c), _) => (
                c,
                if embedded.is_some() {
                    ModelFormat::Nina
                } else {
                    ModelFormat::Reference
                },
            ),
            (None, Some(text)) => {
                if let Some(v) = md.get(meta::FORMAT) {
                    if v != meta::FORMAT_VERSION {
                        return Err(NinaError::Model {
                            file: f.label().to_string(),
                            reason: format!(
                                "format version {v} is newer than this runtime understands ({})",
                                meta::FORMAT_VERSION
                            ),
                        });
                    }
                }
                (FlowConfig::from_json(text)?, ModelFormat::Nina)
            }
            (None, None) => {
                return Err(NinaError::Model {
                    file: f.label().to_string(),
                    reason: format!("no `{}` metadata and no config given", meta::CONFIG),
                })
            }
        };
        let mut model = NinaModel::from_tensors(f, config)?;
        if let Some(enc) = md.get(meta::ENCODER) {
            let ec: EncoderConfig = serde_json::from_str(enc).map_err(|e| NinaError::Model {
                file: f.label().to_string(),
                reason: format!(
                    "metadata `{}` is not a valid encoder description: {e}",
                    meta::ENCODER
                ),
            })?;
            model.encoder = Some(ObsEncoder::load(f, ec, model.config.vlm_dim)?);
        }
        model.meta.format = format;
        model.meta.action_stats = parse_json_meta(f, meta::ACTION_STATS)?;
        model.meta.model_card = parse_json_meta(f, meta::MODEL_CARD)?;
        model.meta.source = md.get(meta::SOURCE).cloned();
        model.meta.unused_tensors = f.unused();
        Ok(model)
    }

    /// Serialises a model in our own format.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut md = HashMap::new();
        md.insert(meta::FORMAT.to_string(), meta::FORMAT_VERSION.to_string());
        md.insert(meta::CONFIG.to_string(), self.config.to_json());
        if let Some(v) = &self.meta.action_stats {
            md.insert(meta::ACTION_STATS.to_string(), v.to_string());
        }
        if let Some(v) = &self.meta.model_card {
            md.insert(meta::MODEL_CARD.to_string(), v.to_string());
        }
        if let Some(v) = &self.meta.source {
            md.insert(meta::SOURCE.to_string(), v.clone());
        }
        if let Some(e) = &self.encoder {
            md.insert(
                meta::ENCODER.to_string(),
                serde_json::to_string(&e.config).expect("encoder config serialises"),
            );
        }
        tensors::serialize(&self.tensors(), md)
    }

    /// Writes the model in our own format (`to_bytes`) to `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        tensors::write_file(path, &self.to_bytes()?)
    }
}

/// Reads a config.json (bounded), naming the file in any error.
pub fn read_config(path: &Path) -> Result<FlowConfig> {
    let text = read_text(path, MAX_JSON_FILE_BYTES)?;
    FlowConfig::from_json(&text).map_err(|e| match e {
        NinaError::Config { field, reason } => NinaError::Config {
            field,
            reason: format!("{reason} (in {})", path.display()),
        },
        other => other,
    })
}

fn parse_json_meta(f: &TensorFile, key: &str) -> Result<Option<serde_json::Value>> {
    match f.metadata().get(key) {
        None => Ok(None),
        Some(s) => serde_json::from_str(s)
            .map(Some)
            .map_err(|e| NinaError::Model {
                file: f.label().to_string(),
                reason: format!("metadata `{key}` is not valid JSON: {e}"),
            }),
    }
}
