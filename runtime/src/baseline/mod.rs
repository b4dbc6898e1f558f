//! The diffusion baseline NinA is compared against: FLOWER's action expert (a DiT with adaLN
//! modulation, RoPE causal self-attention, cross-attention onto the VLM token sequence and SwiGLU),
//! sampled as a rectified flow with 4 Euler steps. burn Modules generic over the backend; loads the
//! reference's state_dict names (spec section 8.4) or seeded random weights at the paper's sizes.

pub mod config;
pub mod model;
pub mod policy;
pub mod weights;

pub use config::FlowerConfig;
pub use model::{Flower, FlowerContext, FlowerRunner};
pub use policy::{BaselineFile, BaselineKind};
pub use weights::FlowerWeights;
