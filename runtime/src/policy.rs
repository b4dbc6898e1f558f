//! `Policy`: what users call. It owns a loaded model and one execution path, validates inputs, draws
//! base noise, applies the reference's final clamp, and says which backend produced each result.
//!
//! Shapes: `h` is [B, vlm_dim]; actions and noise are [B, n, T, D] flattened row-major (B observations,
//! n samples per observation), with T and D from the model's config.

use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use crate::exec::{check_io, BackendInfo, Executor};
use crate::model::NinaModel;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::Arc;

/// Sampled action chunks with their log-likelihoods.
#[derive(Clone, Debug, PartialEq)]
pub struct Samples {
    /// [B, n, T, D] flattened; clamped to [-1, 1] when the policy's clamp is on.
    pub actions: Vec<f32>,
    /// log p(x | h) of the unclamped sample x, [B, n], in nats.
    pub log_prob: Vec<f32>,
    pub n_obs: usize,
    pub n_samples: usize,
}

pub struct Policy {
    model: Arc<NinaModel>,
    exec: Box<dyn Executor>,
    clamp: bool,
    rng: ChaCha8Rng,
}

/// Fills `out` with standard normal noise scaled by `temperature` from a ChaCha8 stream. The same seed
/// gives the same noise on every platform (native and wasm32).
pub fn gaussian_noise(rng: &mut ChaCha8Rng, out: &mut [f32], temperature: f32) {
    for v in out.iter_mut() {
        let e: f32 = StandardNormal.sample(rng);
        *v = e * temperature;
    }
}

/// The noise of a seeded request: a fresh ChaCha8 stream for `seed` (the same on every platform).
pub fn seeded_noise(seed: u64, out: &mut [f32], temperature: f32) {
    gaussian_noise(&mut ChaCha8Rng::seed_from_u64(seed), out, temperature)
}

impl Policy {
    pub fn new(model: Arc<NinaModel>, exec: Box<dyn Executor>) -> Self {
        Policy {
            model,
            exec,
            clamp: true,
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    pub fn config(&self) -> &FlowConfig {
        &self.model.config
    }

    pub fn model(&self) -> &Arc<NinaModel> {
        &self.model
    }

    /// The path and adapter that produce this policy's results.
    pub fn backend(&self) -> &BackendInfo {
        self.exec.info()
    }

    pub fn executor(&self) -> &dyn Executor {
        self.exec.as_ref()
    }

    pub fn executor_mut(&mut self) -> &mut dyn Executor {
        self.exec.as_mut()
    }

    /// The reference clamps sampled actions to [-1, 1]; on by default.
    pub fn set_clamp(&mut self, on: bool) {
        self.clamp = on;
    }

    pub fn clamp(&self) -> bool {
        self.clamp
    }

    /// Restarts the policy's own noise stream (used by `sample` without a seed).
    pub fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    fn chunk_len(&self) -> usize {
        self.model.config.flat_dim()
    }

    /// Draws noise for `n_obs * n_samples` chunks: from a fresh stream when `seed` is given, else from
    /// the policy's stream.
    pub fn draw_noise(
        &mut self,
        n_obs: usize,
        n_samples: usize,
        temperature: f32,
        seed: Option<u64>,
    ) -> Result<Vec<f32>> {
        if !(temperature.is_finite() && temperature >= 0.0) {
            return Err(NinaError::input(
                "temperature",
                format!("must be finite and non-negative, got {temperature}"),
            ));
        }
        let mut z = vec![0.0; n_obs * n_samples * self.chunk_len()];
        match seed {
            Some(s) => gaussian_noise(&mut ChaCha8Rng::seed_from_u64(s), &mut z, temperature),
            None => gaussian_noise(&mut self.rng, &mut z, temperature),
        }
        Ok(z)
    }

    /// `n_samples` chunks per observation, z ~ N(0, temperature^2 I).
    pub fn sample(
        &mut self,
        h: &[f32],
        n_obs: usize,
        n_samples: usize,
        temperature: f32,
        seed: Option<u64>,
    ) -> Result<Samples> {
        let z = self.draw_noise(n_obs, n_samples, temperature, seed)?;
        self.sample_and_log_prob(h, n_obs, &z, n_samples)
    }

    /// Actions for caller-supplied base noise z ([B, n, T, D]), for reproducibility across machines.
    pub fn sample_with_noise(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<Vec<f32>> {
        Ok(self.sample_and_log_prob(h, n_obs, z, n_samples)?.actions)
    }

    /// Actions and their exact log-likelihood from one inverse pass.
    pub fn sample_and_log_prob(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<Samples> {
        check_io(&self.model.config, h, n_obs, "z", z, n_samples)?;
        let mut out = self.exec.inverse(h, n_obs, z, n_samples)?;
        if self.clamp {
            out.actions.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
        }
        Ok(Samples {
            actions: out.actions,
            log_prob: out.log_prob,
            n_obs,
            n_samples,
        })
    }

    /// log p(actions | h) in nats, [B, n].
    pub fn log_prob(
        &mut self,
        actions: &[f32],
        h: &[f32],
        n_obs: usize,
        n_samples: usize,
    ) -> Result<Vec<f32>> {
        check_io(&self.model.config, h, n_obs, "actions", actions, n_samples)?;
        Ok(self.exec.forward(h, n_obs, actions, n_samples)?.log_prob)
    }

    /// The base-space point z = flow(actions | h), [B, n, T, D].
    pub fn latent(
        &mut self,
        actions: &[f32],
        h: &[f32],
        n_obs: usize,
        n_samples: usize,
    ) -> Result<Vec<f32>> {
        check_io(&self.model.config, h, n_obs, "actions", actions, n_samples)?;
        Ok(self.exec.forward(h, n_obs, actions, n_samples)?.latent)
    }

    /// Runs the model's observation encoder (models trained by `nina-train`): states [B, state_dim]
    /// and task ids [B] to h [B, vlm_dim].
    pub fn encode(&self, states: &[f32], tasks: &[usize]) -> Result<Vec<f32>> {
        match &self.model.encoder {
            Some(e) => e.encode(states, tasks),
            None => Err(NinaError::input(
                "obs",
                "this model has no observation encoder; send the embedding `h` instead",
            )),
        }
    }
}
