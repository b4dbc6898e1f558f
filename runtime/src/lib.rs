//! nina-runtime: NinA normalizing-flow action decoders (RealNVP couplings with tanh-bounded scales and
//! PLU layers, conditioned on an observation embedding), loaded from safetensors and run on the CPU,
//! on any wgpu adapter through fused WGSL kernels, or op by op through burn.
//!
//! Data flows one way: a model file -> [`io`] -> [`model::NinaModel`] -> an [`exec`] path ->
//! [`policy::Policy`] -> a front end. No file imports from a layer above its own and no files import
//! each other in a circle: runtime/tests/layers.rs checks both (the layers are listed there and in
//! docs/architecture.md).
//!
//! Using it from Rust is the same two steps every front end takes, then requests:
//!
//! ```
//! use nina_runtime::policy::{BackendChoice, Loaded, Noise, Observation, Policy, Request};
//!
//! # fn main() -> nina_runtime::Result<()> {
//! // Step one: a file (or bytes, or a preset name) becomes a loaded model.
//! let loaded = Loaded::open("../models/lasa-mlp.safetensors", None, 0)?;
//! // Step two: the loaded model on a backend (`auto`: a hardware GPU if there is one, else the CPU).
//! let mut policy = Policy::on(loaded, "cpu".parse::<BackendChoice>()?)?;
//! // Eight chunks for one raw state through the model's encoder (LASA shape 13 from (0.5, -0.3)),
//! // the noise from seed 7: the same numbers as `nina sample --seed 7` and every other front end.
//! let state = [0.5f32, -0.3];
//! let req = Request::sample(&[][..], 1, 8)
//!     .with_obs(Observation::State { states: state[..].into(), tasks: vec![13].into() })
//!     .with_noise(Noise::Seed(7));
//! let out = policy.run(req)?;
//! let (t, d) = (policy.config().act_window_size, policy.config().action_dim);
//! assert_eq!(out.values.len(), 8 * t * d);
//! assert!(out.values.iter().all(|a| (-1.0..=1.0).contains(a))); // clamped, as the reference does
//! assert_eq!(out.log_prob.map(|lp| lp.len()), Some(8));
//! println!("{}", out.backend); // which path and adapter produced it
//! # Ok(())
//! # }
//! ```

#![warn(missing_docs)]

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
