//! nina-train: trains NinA flow policies (and the FLOWER diffusion and regression baselines) on the
//! runtime's own burn definitions, with the reference recipe, and exports them in the runtime's format.

pub mod data;
pub mod eval;
pub mod export;
pub mod models;
pub mod optim;
pub mod trainer;

pub use data::Dataset;
pub use models::{Arch, Kind, Policy, Size};
pub use trainer::{Hyper, Reschedule, Trainer};

/// The CPU training backend: burn's flex backend (pure Rust, SIMD) under Autodiff.
pub type CpuBackend = burn::backend::Autodiff<burn::backend::Flex>;
/// burn-ndarray under Autodiff (the CPU backend before flex: docs/performance.md compares them).
pub type NdarrayBackend = burn::backend::Autodiff<burn::backend::NdArray<f32>>;
/// Any wgpu adapter.
pub type WgpuBackend = burn::backend::Autodiff<burn::backend::Wgpu<f32>>;
/// NVIDIA GPUs through burn-cuda (feature `cuda`).
#[cfg(feature = "cuda")]
pub type CudaBackend = burn::backend::Autodiff<burn::backend::Cuda<f32>>;

/// The encoder for a dataset: normalised state and (for multi-task data) a task embedding, one hidden
/// layer, into `vlm_dim`.
/// The task count an observation encoder for `data` embeds (0: a single-task dataset, no embedding).
pub fn encoder_tasks(data: &Dataset) -> usize {
    match data.num_tasks() {
        n if n > 1 => n,
        _ => 0,
    }
}

pub fn encoder_for(
    data: &Dataset,
    task_dim: usize,
    hidden: usize,
) -> nina_runtime::model::encoder::EncoderConfig {
    let (mean, std) = data.state_stats();
    nina_runtime::model::encoder::EncoderConfig {
        state_dim: data.state_dim,
        num_tasks: encoder_tasks(data),
        task_dim,
        hidden: vec![hidden],
        state_mean: mean,
        state_std: std,
    }
}
