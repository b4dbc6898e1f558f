//! nina-runtime: NinA normalizing-flow action decoders (RealNVP couplings with tanh-bounded scales and
//! PLU layers, conditioned on an observation embedding), loaded from safetensors and run on the CPU,
//! on any wgpu adapter through fused WGSL kernels, or op by op through burn.
//!
//! Data flows one way: a model file -> [`io`] -> [`model::NinaModel`] -> an [`exec`] path ->
//! [`policy::Policy`] -> a front end. No file imports from a layer above its own and no files import
//! each other in a circle: runtime/tests/layers.rs checks both (the layers are listed there and in
//! docs/architecture.md).

pub mod baseline;
pub mod card;
pub mod config;
pub mod error;
pub mod exec;
#[cfg(feature = "burn")]
pub mod flow;
pub mod io;
mod linalg;
pub mod model;
pub mod policy;

pub use config::{Backbone, FlowConfig};
pub use error::{NinaError, Result};
pub use exec::{BackendInfo, Executor, PathKind};
pub use model::NinaModel;
pub use policy::{Limits, Policy, PolicyKind, Request, Rules, Samples};
