//! What kind of policy a model file holds: the `nina.kind` metadata, read before anything else, since it
//! decides which model the file's tensors are loaded into.

use super::names::meta;
use super::tensors::TensorFile;
use crate::error::{NinaError, Result};

/// What kind of policy a model file holds (`nina.kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyKind {
    /// A NinA flow: sampling and exact log-likelihoods.
    Nina,
    /// The FLOWER diffusion baseline (nina-train): sampling only.
    Flower,
    /// The MSE regression head (nina-train): one deterministic chunk.
    Mse,
}

/// A kind serialises as its `nina.kind` name (`"nina"`, `"flower"`, `"mse"`).
impl serde::Serialize for PolicyKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl PolicyKind {
    /// The kind's `nina.kind` metadata value: `"nina"`, `"flower"` or `"mse"`.
    pub fn as_str(self) -> &'static str {
        match self {
            PolicyKind::Nina => "nina",
            PolicyKind::Flower => "flower",
            PolicyKind::Mse => "mse",
        }
    }

    /// Whether the policy has an exact log-likelihood (only NinA flows do).
    pub fn has_density(self) -> bool {
        self == PolicyKind::Nina
    }
}

/// The policy kind stored in an open file (`nina.kind`); an unknown kind is an error naming it.
pub fn policy_kind(f: &TensorFile) -> Result<PolicyKind> {
    match f.metadata().get(meta::KIND).map(String::as_str) {
        None | Some("nina") => Ok(PolicyKind::Nina),
        Some("flower") => Ok(PolicyKind::Flower),
        Some("mse") => Ok(PolicyKind::Mse),
        Some(other) => Err(NinaError::Model {
            file: f.label().to_string(),
            reason: format!(
                "unknown policy kind `{other}` in `{}` (expected nina, flower or mse)",
                meta::KIND
            ),
        }),
    }
}
