//! `FlowConfig`: the hyperparameters of a NinA action head, under the reference's own names
//! (`backbone`, `n_layers`, `affine_dim`, ...). Every shape in the runtime is derived from here.

use crate::error::{NinaError, Result};
use serde::{Deserialize, Serialize};
use std::fmt;

/// The conditioner inside each affine coupling.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backbone {
    /// Two separate 3-Linear MLPs (scale and shift) on concat(x1, c); the flow acts on the flat chunk.
    Mlp,
    /// A per-token Transformer over the first half of the timesteps; the flow permutes tokens.
    Trans,
}

impl Backbone {
    /// Parses a backbone name: `mlp`, or `trans` / `transformer`; anything else is a `backbone` config error.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "mlp" => Ok(Backbone::Mlp),
            "trans" | "transformer" => Ok(Backbone::Trans),
            other => Err(NinaError::config(
                "backbone",
                format!("unknown backbone `{other}` (expected `mlp` or `trans`)"),
            )),
        }
    }

    /// The reference's name for the backbone: `"mlp"` or `"trans"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Backbone::Mlp => "mlp",
            Backbone::Trans => "trans",
        }
    }
}

impl fmt::Display for Backbone {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Hyperparameters of one NinA head (`cond_proj` + RealNVP).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FlowConfig {
    /// Which conditioner the couplings use (MLP or Transformer).
    pub backbone: Backbone,
    /// K, the number of (Permutation, coupling, PLU) steps.
    pub n_layers: usize,
    /// Hidden width of the conditioner (h).
    pub affine_dim: usize,
    /// N, Transformer sub-blocks per coupling (unused by the MLP backbone).
    pub block_depth: usize,
    /// Attention heads (Transformer only).
    pub n_heads: usize,
    /// Whether each flow step ends with an `InvertiblePLU` layer over the flat F-vector.
    pub use_plu: bool,
    /// T, the chunk length.
    pub act_window_size: usize,
    /// D, the action dimension.
    pub action_dim: usize,
    /// Width of the observation embedding h fed to `cond_proj`.
    pub vlm_dim: usize,
    /// Width of c = cond_proj(h).
    pub cond_dim: usize,
}

/// Upper bounds on every size field, far above any real model (the paper's NinA-Transformer: K 18,
/// h 256, N 3, 16 heads, T 10, D 7, vlm 1024, cond 256); docs/formats.md lists them.
pub const BOUNDS: &[(&str, usize)] = &[
    ("n_layers", 1024),
    ("affine_dim", 16384),
    ("block_depth", 64),
    ("n_heads", 1024),
    ("act_window_size", 4096),
    ("action_dim", 4096),
    ("vlm_dim", 65536),
    ("cond_dim", 65536),
];

/// Bound on F = T x D (the PLU matrices are F x F).
pub const MAX_FLAT_DIM: usize = 4096;

/// The raw JSON form: the reference's `config.json` (extra keys such as `batch`, `seed`, `params` are
/// ignored) or our own `nina.config` metadata.
#[derive(Deserialize)]
struct RawConfig {
    backbone: Option<String>,
    n_layers: Option<usize>,
    affine_dim: Option<usize>,
    block_depth: Option<usize>,
    n_heads: Option<usize>,
    use_plu: Option<bool>,
    act_window_size: Option<usize>,
    action_dim: Option<usize>,
    vlm_dim: Option<usize>,
    cond_dim: Option<usize>,
}

fn required<T>(v: Option<T>, field: &str) -> Result<T> {
    v.ok_or_else(|| NinaError::config(field, "missing"))
}

impl FlowConfig {
    /// The paper's NinA-MLP: K = 28, h = 64, on LIBERO chunks (T = 10, D = 7).
    pub fn nina_mlp() -> Self {
        FlowConfig {
            backbone: Backbone::Mlp,
            n_layers: 28,
            affine_dim: 64,
            block_depth: 3,
            n_heads: 1,
            use_plu: true,
            act_window_size: 10,
            action_dim: 7,
            vlm_dim: 1024,
            cond_dim: 256,
        }
    }

    /// The paper's NinA-Transformer: K = 18, h = 256, N = 3, 16 heads.
    pub fn nina_transformer() -> Self {
        FlowConfig {
            backbone: Backbone::Trans,
            n_layers: 18,
            affine_dim: 256,
            block_depth: 3,
            n_heads: 16,
            ..Self::nina_mlp()
        }
    }

    /// A preset by the names the benchmark records use.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "nina-mlp" => Some(Self::nina_mlp()),
            "nina-transformer" => Some(Self::nina_transformer()),
            _ => None,
        }
    }

    /// Parses and validates a JSON config (reference `config.json` or our metadata).
    pub fn from_json(text: &str) -> Result<Self> {
        let raw: RawConfig = serde_json::from_str(text)
            .map_err(|e| NinaError::config("<json>", format!("invalid config JSON: {e}")))?;
        let backbone = Backbone::parse(&required(raw.backbone, "backbone")?)?;
        let cfg = FlowConfig {
            backbone,
            n_layers: required(raw.n_layers, "n_layers")?,
            affine_dim: required(raw.affine_dim, "affine_dim")?,
            block_depth: raw.block_depth.unwrap_or(1),
            n_heads: raw.n_heads.unwrap_or(1),
            use_plu: raw.use_plu.unwrap_or(true),
            act_window_size: raw.act_window_size.unwrap_or(10),
            action_dim: raw.action_dim.unwrap_or(7),
            vlm_dim: raw.vlm_dim.unwrap_or(1024),
            cond_dim: raw.cond_dim.unwrap_or(256),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as the compact JSON stored in `nina.config` metadata.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("FlowConfig serialises")
    }

    /// Rejects shapes the reference cannot express (odd halves, heads that do not divide the width)
    /// and sizes past [`BOUNDS`] (a file's metadata is checked before any of it sizes an
    /// allocation or a loop).
    pub fn validate(&self) -> Result<()> {
        self.check_bounds()?;
        let positive = [
            ("n_layers", self.n_layers),
            ("affine_dim", self.affine_dim),
            ("act_window_size", self.act_window_size),
            ("action_dim", self.action_dim),
            ("vlm_dim", self.vlm_dim),
            ("cond_dim", self.cond_dim),
        ];
        for (field, v) in positive {
            if v == 0 {
                return Err(NinaError::config(field, "must be positive"));
            }
        }
        match self.backbone {
            Backbone::Mlp => {
                if self.flat_dim() % 2 != 0 {
                    return Err(NinaError::config(
                        "action_dim",
                        format!(
                            "the MLP backbone splits the flat chunk in halves: act_window_size x action_dim = {} must be even",
                            self.flat_dim()
                        ),
                    ));
                }
            }
            Backbone::Trans => {
                if self.act_window_size % 2 != 0 {
                    return Err(NinaError::config(
                        "act_window_size",
                        format!(
                            "the Transformer backbone splits the tokens in halves: {} must be even",
                            self.act_window_size
                        ),
                    ));
                }
                if self.block_depth == 0 {
                    return Err(NinaError::config("block_depth", "must be positive"));
                }
                if self.n_heads == 0 || self.affine_dim % self.n_heads != 0 {
                    return Err(NinaError::config(
                        "n_heads",
                        format!(
                            "{} heads do not divide affine_dim {}",
                            self.n_heads, self.affine_dim
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Every size field against [`BOUNDS`] (and F = T x D against [`MAX_FLAT_DIM`]), before any of
    /// them sizes an allocation or a loop; `validate` starts with it, and the baselines' shapes use it
    /// alone.
    pub fn check_bounds(&self) -> Result<()> {
        for (field, max) in BOUNDS {
            let v = self.field(field);
            if v > *max {
                return Err(NinaError::config(
                    *field,
                    format!("{v} is past the bound of {max} (docs/formats.md: every real model is far inside it)"),
                ));
            }
        }
        if self.flat_dim() > MAX_FLAT_DIM {
            return Err(NinaError::config(
                "action_dim",
                format!(
                    "act_window_size x action_dim = {} is past the bound of {MAX_FLAT_DIM} (the PLU layers are F x F)",
                    self.flat_dim()
                ),
            ));
        }
        Ok(())
    }

    /// F = T * D, the length of the flattened chunk (and of the PLU layers).
    pub fn flat_dim(&self) -> usize {
        self.act_window_size.saturating_mul(self.action_dim)
    }

    fn field(&self, name: &str) -> usize {
        match name {
            "n_layers" => self.n_layers,
            "affine_dim" => self.affine_dim,
            "block_depth" => self.block_depth,
            "n_heads" => self.n_heads,
            "act_window_size" => self.act_window_size,
            "action_dim" => self.action_dim,
            "vlm_dim" => self.vlm_dim,
            "cond_dim" => self.cond_dim,
            _ => 0,
        }
    }

    /// Length of the stored permutations: F for the MLP, T (tokens) for the Transformer.
    pub fn perm_dim(&self) -> usize {
        match self.backbone {
            Backbone::Mlp => self.flat_dim(),
            Backbone::Trans => self.act_window_size,
        }
    }

    /// Number of scalars in the conditioning half x1 (and in the transformed half x2).
    pub fn half_dim(&self) -> usize {
        self.flat_dim() / 2
    }

    /// Transformer: number of x1 tokens.
    pub fn half_tokens(&self) -> usize {
        self.act_window_size / 2
    }

    /// Transformer: width of one attention head, `affine_dim / n_heads`.
    pub fn head_dim(&self) -> usize {
        self.affine_dim / self.n_heads.max(1)
    }

    /// Modules per flow step in the reference's `nn.ModuleList` (3 with PLU, 2 without).
    pub fn modules_per_step(&self) -> usize {
        if self.use_plu {
            3
        } else {
            2
        }
    }

    /// A one-line human description.
    pub fn describe(&self) -> String {
        match self.backbone {
            Backbone::Mlp => format!(
                "NinA-MLP K={} h={} plu={} T={} D={} vlm_dim={} cond_dim={}",
                self.n_layers,
                self.affine_dim,
                self.use_plu,
                self.act_window_size,
                self.action_dim,
                self.vlm_dim,
                self.cond_dim
            ),
            Backbone::Trans => format!(
                "NinA-Transformer K={} h={} N={} heads={} plu={} T={} D={} vlm_dim={} cond_dim={}",
                self.n_layers,
                self.affine_dim,
                self.block_depth,
                self.n_heads,
                self.use_plu,
                self.act_window_size,
                self.action_dim,
                self.vlm_dim,
                self.cond_dim
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_config_parses_and_ignores_extras() {
        let j = r#"{"backbone":"trans","n_layers":2,"affine_dim":32,"block_depth":1,"n_heads":4,
            "use_plu":true,"act_window_size":10,"action_dim":7,"vlm_dim":1024,"cond_dim":256,
            "batch":4,"seed":320,"params":362696}"#;
        let c = FlowConfig::from_json(j).unwrap();
        assert_eq!(c.backbone, Backbone::Trans);
        assert_eq!(c.perm_dim(), 10);
        assert_eq!(c.head_dim(), 8);
        let back = FlowConfig::from_json(&c.to_json()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn bad_configs_name_the_field() {
        let e = FlowConfig::from_json(r#"{"backbone":"rnn","n_layers":2,"affine_dim":8}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("backbone") && e.contains("rnn"), "{e}");
        let e = FlowConfig::from_json(r#"{"backbone":"mlp","affine_dim":8}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("n_layers") && e.contains("missing"), "{e}");
        let e = FlowConfig::from_json(
            r#"{"backbone":"trans","n_layers":2,"affine_dim":30,"n_heads":4}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("n_heads"), "{e}");
        let e = FlowConfig::from_json(
            r#"{"backbone":"mlp","n_layers":2,"affine_dim":8,"act_window_size":3,"action_dim":3}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("even"), "{e}");
    }

    #[test]
    fn absurd_sizes_are_refused_before_use() {
        for (field, v) in [
            ("n_layers", "1000000000000"),
            ("n_layers", "4611686018427387904"),
            ("block_depth", "1000000000000"),
            ("affine_dim", "1000000000000"),
            ("vlm_dim", "18446744073709551615"),
        ] {
            let mut j: serde_json::Value = serde_json::from_str(
                r#"{"backbone":"trans","n_layers":2,"affine_dim":32,"n_heads":4,"block_depth":1}"#,
            )
            .unwrap();
            j[field] = serde_json::from_str(v).unwrap();
            let e = FlowConfig::from_json(&j.to_string())
                .unwrap_err()
                .to_string();
            assert!(e.contains(field) && e.contains("bound"), "{field}={v}: {e}");
        }
        let e = FlowConfig::from_json(
            r#"{"backbone":"mlp","n_layers":2,"affine_dim":8,"act_window_size":4096,"action_dim":4096}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("F x F"), "{e}");
    }
}
