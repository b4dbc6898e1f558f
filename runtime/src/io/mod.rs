//! The file layer: safetensors files read with bounds (`file`, `tensors`), the one table of tensor and
//! metadata names (`names`), and the policy kind a file declares (`kind`). What the tensors become is
//! the model's business (`crate::model::file`). See `docs/formats.md`.

pub mod file;
pub mod kind;
pub mod names;
pub mod tensors;

pub use file::{read_bounded, read_text, MAX_JSON_FILE_BYTES, MAX_MODEL_FILE_BYTES};
pub use kind::{policy_kind, PolicyKind};
pub use tensors::{OutTensor, TensorFile};
