//! Export of trained policies (their EMA weights). NinA policies become the runtime's own model format
//! (config, encoder, action statistics and a model card in the metadata), which `nina` and the browser
//! load. The two baselines are written in the same container (`nina.kind` = `flower` or `mse`) for the
//! training crate's evaluation and the benchmark server.

use crate::models::{conditioner_dropout, Arch, Kind, MsePolicy, NinaPolicy, Policy, Size};
use anyhow::{Context, Result};
use burn::prelude::*;
use nina_runtime::flow::convert::linear_back;
use nina_runtime::io::{self, names::meta, tensors, OutTensor};
use nina_runtime::FlowConfig;
use nina_runtime::NinaModel;
use std::collections::HashMap;
use std::path::Path;

pub use nina_runtime::baseline::policy::KIND;

/// The NinA model (for NinA policies) with its card.
pub fn nina_model<B: Backend>(
    p: &Policy<B>,
    card: serde_json::Value,
    action_stats: Option<serde_json::Value>,
) -> Option<NinaModel> {
    match p {
        Policy::Nina(n) => {
            let mut m = n.head.to_model();
            m.meta.model_card = Some(card);
            m.meta.action_stats = action_stats;
            m.meta.source = Some("trained by nina-train".into());
            Some(m)
        }
        _ => None,
    }
}

/// Writes any policy to `path`, and its Markdown model card beside it (`path` with `.md`).
pub fn save<B: Backend>(
    p: &Policy<B>,
    arch: &Arch,
    card: serde_json::Value,
    action_stats: Option<serde_json::Value>,
    path: &Path,
) -> Result<()> {
    save_weights(p, arch, card, action_stats, path)?;
    write_card(path)
}

/// The Markdown card of the model file at `path` (Hugging Face convention, generated from what the
/// file embeds: `nina card` writes the same), as `path` with the extension `.md`.
pub fn write_card(path: &Path) -> Result<()> {
    let f = nina_runtime::io::TensorFile::open(path)?;
    let name = path.file_name().map_or_else(
        || "model.safetensors".into(),
        |n| n.to_string_lossy().into_owned(),
    );
    let md = nina_runtime::card::markdown(&f, &name)?;
    let out = path.with_extension("md");
    std::fs::write(&out, md).with_context(|| format!("writing {}", out.display()))
}

fn save_weights<B: Backend>(
    p: &Policy<B>,
    arch: &Arch,
    card: serde_json::Value,
    action_stats: Option<serde_json::Value>,
    path: &Path,
) -> Result<()> {
    if let Some(m) = nina_model(p, card.clone(), action_stats.clone()) {
        return m
            .save(path)
            .with_context(|| format!("writing {}", path.display()));
    }
    let mut t: Vec<(String, OutTensor)> = Vec::new();
    let mut md = HashMap::new();
    md.insert(meta::FORMAT.to_string(), meta::FORMAT_VERSION.to_string());
    md.insert(meta::MODEL_CARD.to_string(), card.to_string());
    md.insert(
        meta::ENCODER.to_string(),
        serde_json::to_string(&arch.encoder)?,
    );
    md.insert("nina.arch".to_string(), serde_json::to_string(arch)?);
    if let Some(a) = action_stats {
        md.insert(meta::ACTION_STATS.to_string(), a.to_string());
    }
    let enc = match p {
        Policy::Flower(f) => {
            md.insert(KIND.into(), "flower".into());
            md.insert(
                "nina.flower_config".into(),
                serde_json::to_string(&f.flower.config)?,
            );
            for (name, (shape, data)) in f.flower.to_weights().tensors {
                t.push((name, OutTensor::f32(&shape, &data)));
            }
            &f.encoder
        }
        Policy::Mse(m) => {
            md.insert(KIND.into(), "mse".into());
            push_mse(m, &mut t);
            &m.encoder
        }
        Policy::Nina(_) => unreachable!("handled above"),
    };
    enc.to_model().push(&mut t);
    tensors::write_file(path, &tensors::serialize(&t, md)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn push_mse<B: Backend>(m: &MsePolicy<B>, t: &mut Vec<(String, OutTensor)>) {
    for (i, l) in [&m.l0, &m.l1, &m.l2].into_iter().enumerate() {
        linear_back(l).push(&format!("mse.net.{}", 2 * i), t);
    }
}

/// Reads back any exported policy (the inverse of [`save`]) for evaluation.
pub fn load<B: Backend>(
    path: &Path,
    device: &B::Device,
) -> Result<(Policy<B>, Option<Arch>, Option<NinaModel>)> {
    load_opened(path, &io::TensorFile::open(path)?, 0.0, device)
}

/// An exported policy to train further (`nina-train train --init`): its weights (the EMA weights the
/// file holds), its architecture, and the file's model card (`null` if it has none). `dropout` is the
/// NinA-Transformer conditioner's (see `Hyper::dropout`); other kinds have none. NinA files carry no
/// `nina.arch`: the architecture is rebuilt from their flow config and encoder, and a config that no
/// nina-train size preset (with its coupling-step count) gives is refused.
pub fn load_for_training<B: Backend>(
    path: &Path,
    dropout: f64,
    device: &B::Device,
) -> Result<(Policy<B>, Arch, serde_json::Value)> {
    let f = io::TensorFile::open(path)?;
    let card = f
        .metadata()
        .get(meta::MODEL_CARD)
        .map(|s| serde_json::from_str(s))
        .transpose()
        .with_context(|| format!("{}: the model card is not valid JSON", path.display()))?
        .unwrap_or(serde_json::Value::Null);
    let (p, arch, nina) = load_opened(path, &f, dropout, device)?;
    let arch = match (arch, nina) {
        (Some(a), _) => a,
        (None, Some(m)) => nina_arch(&m)
            .with_context(|| format!("{}: cannot train this NinA model further", path.display()))?,
        (None, None) => anyhow::bail!("{}: no architecture (`nina.arch`)", path.display()),
    };
    Ok((p, arch, card))
}

/// The [`Arch`] whose `flow_config()` is this NinA model's config.
fn nina_arch(m: &NinaModel) -> Result<Arch> {
    let c = &m.config;
    let encoder = m
        .encoder
        .as_ref()
        .map(|e| e.config.clone())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "it has no observation encoder (a head conditioned on external embeddings)"
            )
        })?;
    let kind = match c.backbone {
        nina_runtime::Backbone::Trans => Kind::NinaTransformer,
        _ => Kind::NinaMlp,
    };
    for size in [Size::Small, Size::Paper] {
        let a = Arch {
            kind,
            size,
            horizon: c.act_window_size,
            action_dim: c.action_dim,
            encoder: encoder.clone(),
            vlm_dim: c.vlm_dim,
            flow_steps: None,
        };
        let preset = a.flow_config();
        if (FlowConfig {
            n_layers: c.n_layers,
            ..preset.clone()
        }) == *c
        {
            let flow_steps = (preset.n_layers != c.n_layers).then_some(c.n_layers);
            return Ok(Arch { flow_steps, ..a });
        }
    }
    anyhow::bail!(
        "its flow config ({}) is no nina-train size preset (small or paper) of a {}",
        serde_json::to_string(c).unwrap_or_default(),
        kind.as_str()
    )
}

/// [`load`] from an opened file (`path` names it in errors), with the NinA-Transformer conditioner
/// dropout `dropout` (0 for inference).
fn load_opened<B: Backend>(
    path: &Path,
    f: &io::TensorFile,
    dropout: f64,
    device: &B::Device,
) -> Result<(Policy<B>, Option<Arch>, Option<NinaModel>)> {
    use crate::models::FlowerPolicy;
    use nina_runtime::baseline::{Flower, FlowerConfig, FlowerWeights};
    use nina_runtime::flow::convert::linear;
    use nina_runtime::flow::encoder::Encoder;
    use nina_runtime::model::encoder::{EncoderConfig, ObsEncoder};
    let md = f.metadata().clone();
    let arch: Option<Arch> = md
        .get("nina.arch")
        .map(|s| serde_json::from_str(s))
        .transpose()
        .context("nina.arch")?;
    match md.get(KIND).map(String::as_str) {
        None | Some("nina") => {
            let m = nina_runtime::NinaModel::from_file(f, None)?;
            let p = Policy::Nina(NinaPolicy {
                head: nina_runtime::flow::NinaHead::with_dropout(
                    &m,
                    conditioner_dropout(
                        m.config.backbone == nina_runtime::Backbone::Trans,
                        dropout,
                    ),
                    device,
                ),
            });
            Ok((p, arch, Some(m)))
        }
        Some(kind) => {
            let arch = arch.ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: a `{kind}` policy file without `nina.arch`",
                    path.display()
                )
            })?;
            let ec: EncoderConfig = serde_json::from_str(
                md.get(meta::ENCODER)
                    .ok_or_else(|| anyhow::anyhow!("no encoder"))?,
            )?;
            let enc = Encoder::new(&ObsEncoder::load(f, ec, arch.vlm_dim)?, device);
            let p = match kind {
                "flower" => {
                    let cfg: FlowerConfig = serde_json::from_str(
                        md.get("nina.flower_config")
                            .ok_or_else(|| anyhow::anyhow!("no nina.flower_config"))?,
                    )?;
                    Policy::Flower(FlowerPolicy {
                        encoder: enc,
                        flower: Flower::new(&FlowerWeights::load(f, cfg)?, device)?,
                    })
                }
                "mse" => {
                    let (h, out) = (arch.mse_hidden(), arch.horizon * arch.action_dim);
                    let l = |i: usize, o: usize, inp: usize| -> Result<_> {
                        Ok(linear::<B>(
                            &nina_runtime::model::Linear::load(
                                f,
                                &format!("mse.net.{}", 2 * i),
                                o,
                                inp,
                                true,
                            )?,
                            device,
                        ))
                    };
                    Policy::Mse(MsePolicy {
                        encoder: enc,
                        l0: l(0, h, arch.vlm_dim)?,
                        l1: l(1, h, h)?,
                        l2: l(2, out, h)?,
                    })
                }
                other => anyhow::bail!("{}: unknown policy kind `{other}`", path.display()),
            };
            Ok((p, Some(arch), None))
        }
    }
}
