//! The diffusion baseline NinA is compared against: FLOWER's action expert (a DiT with adaLN
//! modulation, RoPE causal self-attention, cross-attention onto the VLM token sequence and SwiGLU),
//! sampled as a rectified flow with 4 Euler steps. burn Modules generic over the backend; loads the
//! reference's state_dict names (spec section 8.4) or seeded random weights at the paper's sizes.

//! The config (and its bounds) is plain Rust and always built, so a lean build can still read and
//! check a FLOWER file's metadata; the model, its weights and the executors need the `burn` feature.

pub mod config;
#[cfg(feature = "burn")]
pub mod model;
#[cfg(feature = "burn")]
pub mod policy;
#[cfg(feature = "burn")]
pub mod weights;

pub use config::FlowerConfig;
#[cfg(feature = "burn")]
pub use model::{Flower, FlowerContext, FlowerRunner};
#[cfg(feature = "burn")]
pub use policy::{BaselineFile, BaselineKind};
#[cfg(feature = "burn")]
pub use weights::FlowerWeights;
