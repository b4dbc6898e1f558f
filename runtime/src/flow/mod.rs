//! The NinA action head as burn Modules, generic over `B: Backend`: the reference path for parity and
//! the substrate of the training crate. Built from (and exported back to) [`crate::model::NinaModel`].

pub mod convert;
pub mod coupling_mlp;
pub mod coupling_trans;
pub mod encoder;
pub mod head;
pub mod permutation;
pub mod plu;
pub mod realnvp;

pub use coupling_trans::TransDropout;
pub use head::NinaHead;
pub use realnvp::{log_normal, InverseCache, RealNvp};
