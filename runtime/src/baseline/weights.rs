//! FLOWER's weights by the reference's own state_dict names (spec section 8.4): the eef_delta path the
//! forward pass uses. A full checkpoint also holds the other action spaces' encoders, decoders and
//! AdaLN controllers and the unused action-space embedder; they are accepted and reported as unused.

use super::config::FlowerConfig;
use crate::error::{NinaError, Result};
use crate::io::tensors::TensorFile;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// Sinusoid width of the time and frequency embedders.
pub const FREQ_DIM: usize = 256;
/// Hidden width of each block's adaLN modulation MLP.
pub const ADALN_HIDDEN: usize = 256;

/// How a tensor is initialised for random weights.
#[derive(Clone, Copy, PartialEq)]
enum Init {
    /// U(+-1/sqrt(fan_in)), fan_in = the last dimension.
    Fan,
    /// RMSNorm weights.
    Ones,
    /// RoPE tables (computed, not random).
    RopeCos,
    RopeSin,
}

/// Every tensor the forward pass reads: (name, shape, init).
fn specs(c: &FlowerConfig) -> Vec<(String, Vec<usize>, Init)> {
    let (d, v, hm, hd, a) = (
        c.dit_dim,
        c.vlm_dim,
        c.mlp_hidden,
        c.head_dim(),
        c.action_dim,
    );
    let mut s: Vec<(String, Vec<usize>, Init)> = Vec::new();
    let mut add = |n: &str, shape: &[usize], i: Init| s.push((n.to_string(), shape.to_vec(), i));
    add("cond_linear.weight", &[d, v], Init::Fan);
    add("cond_norm.weight", &[v], Init::Ones);
    for e in ["t_embedder", "frequency_embedder"] {
        add(&format!("{e}.mlp.0.weight"), &[d, FREQ_DIM], Init::Fan);
        add(&format!("{e}.mlp.0.bias"), &[d], Init::Fan);
        add(&format!("{e}.mlp.2.weight"), &[d, d], Init::Fan);
        add(&format!("{e}.mlp.2.bias"), &[d], Init::Fan);
    }
    add("action_encoders.eef_delta.fc1.weight", &[d, a], Init::Fan);
    add("action_encoders.eef_delta.fc1.bias", &[d], Init::Fan);
    add("action_encoders.eef_delta.fc2.weight", &[d, d], Init::Fan);
    add("action_encoders.eef_delta.fc2.bias", &[d], Init::Fan);
    add("action_decoders.eef_delta.weight", &[a, d], Init::Fan);
    add("action_decoders.eef_delta.bias", &[a], Init::Fan);
    add("adaln.eef_delta.modCX.1.weight", &[9 * d, d], Init::Fan);
    for i in 0..c.n_layers {
        let p = |n: &str| format!("dit.{i}.{n}");
        for n in ["norm1", "norm2", "norm3"] {
            add(&p(&format!("{n}.weight")), &[d], Init::Ones);
        }
        add(
            &p("self_attn.cos"),
            &[c.rope_max_len, hd / 2],
            Init::RopeCos,
        );
        add(
            &p("self_attn.sin"),
            &[c.rope_max_len, hd / 2],
            Init::RopeSin,
        );
        add(&p("self_attn.qkv.weight"), &[3 * d, d], Init::Fan);
        add(&p("self_attn.proj.weight"), &[d, d], Init::Fan);
        add(&p("self_attn.q_norm.weight"), &[hd], Init::Ones);
        add(&p("self_attn.k_norm.weight"), &[hd], Init::Ones);
        for n in ["q_proj", "k_proj", "v_proj", "proj"] {
            add(&p(&format!("cross_attn.{n}.weight")), &[d, d], Init::Fan);
        }
        add(&p("cross_attn.q_norm.weight"), &[hd], Init::Ones);
        add(&p("cross_attn.k_norm.weight"), &[hd], Init::Ones);
        add(&p("mlp.fc1.weight"), &[hm, d], Init::Fan);
        add(&p("mlp.fc2.weight"), &[hm, d], Init::Fan);
        add(&p("mlp.proj.weight"), &[d, hm], Init::Fan);
        add(
            &p("adaLN_modulation.1.weight"),
            &[ADALN_HIDDEN, d],
            Init::Fan,
        );
        add(&p("adaLN_modulation.1.bias"), &[ADALN_HIDDEN], Init::Fan);
        add(
            &p("adaLN_modulation.2.weight"),
            &[6 * d, ADALN_HIDDEN],
            Init::Fan,
        );
        add(&p("adaLN_modulation.2.bias"), &[6 * d], Init::Fan);
    }
    s
}

/// The RoPE tables: angle(pos, k) = pos * theta^(-2k / hd), k < hd/2 (computed in f32 like the reference).
fn rope(c: &FlowerConfig, sin: bool) -> Vec<f32> {
    let hd = c.head_dim();
    let mut out = Vec::with_capacity(c.rope_max_len * hd / 2);
    for pos in 0..c.rope_max_len {
        for k in 0..hd / 2 {
            let inv = 1.0 / (c.rope_theta as f32).powf(2.0 * k as f32 / hd as f32);
            let ang = pos as f32 * inv;
            out.push(if sin { ang.sin() } else { ang.cos() });
        }
    }
    out
}

/// Named f32 tensors of one FLOWER action expert.
#[derive(Clone, Debug)]
pub struct FlowerWeights {
    /// The hyperparameters every shape follows.
    pub config: FlowerConfig,
    /// Reference name to (shape, row-major f32 values), for every tensor the forward pass reads.
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// Tensors in the file the forward pass does not read.
    pub unused: Vec<String>,
}

impl FlowerWeights {
    /// Reads every tensor the forward pass needs, by name and exact shape. RoPE tables missing from
    /// the file are computed.
    pub fn load(f: &TensorFile, config: FlowerConfig) -> Result<Self> {
        config.validate()?;
        let mut tensors = BTreeMap::new();
        for (name, shape, init) in specs(&config) {
            let data = match (f.contains(&name), init) {
                (false, Init::RopeCos) => rope(&config, false),
                (false, Init::RopeSin) => rope(&config, true),
                _ => f.f32(&name, &shape)?,
            };
            tensors.insert(name, (shape, data));
        }
        Ok(FlowerWeights {
            config,
            tensors,
            unused: f.unused(),
        })
    }

    /// Seeded random weights (PyTorch-style fan-in uniform; norms one; the adaLN controller random
    /// too, instead of the reference's zero init, so every path computes something).
    pub fn random(config: FlowerConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut tensors = BTreeMap::new();
        for (name, shape, init) in specs(&config) {
            let n: usize = shape.iter().product();
            let data = match init {
                Init::Fan => {
                    let fan = *shape.last().unwrap_or(&1) as f32;
                    let fan = if shape.len() == 1 { n as f32 } else { fan };
                    let k = 1.0 / fan.sqrt();
                    (0..n)
                        .map(|_| (rng.random::<f32>() * 2.0 - 1.0) * k)
                        .collect()
                }
                Init::Ones => vec![1.0; n],
                Init::RopeCos => rope(&config, false),
                Init::RopeSin => rope(&config, true),
            };
            tensors.insert(name, (shape, data));
        }
        Ok(FlowerWeights {
            config,
            tensors,
            unused: Vec::new(),
        })
    }

    /// The values of tensor `name`; a [`NinaError::MissingTensor`] if there is none.
    pub fn get(&self, name: &str) -> Result<&[f32]> {
        self.tensors
            .get(name)
            .map(|(_, v)| v.as_slice())
            .ok_or_else(|| NinaError::MissingTensor {
                file: "<flower weights>".into(),
                name: name.to_string(),
            })
    }

    /// Parameters the forward pass uses (the RoPE tables are buffers, not counted).
    pub fn n_params(&self) -> usize {
        self.tensors
            .iter()
            .filter(|(n, _)| !n.ends_with(".cos") && !n.ends_with(".sin"))
            .map(|(_, (_, v))| v.len())
            .sum()
    }
}
