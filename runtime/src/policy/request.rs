//! What a front end asks the policy for: observations (embeddings, raw states for the model's encoder,
//! or either), how many samples of each, and the work (sample with noise from a seed, the policy's
//! stream or the caller; log p of given chunks; the latent of given chunks). Arrays are borrowed where
//! the caller has them (the Python binding, the CLI) and owned where they arrive in a frame (the
//! server).

use std::borrow::Cow;

/// The observations of a request, [B, ...] row-major.
#[derive(Clone, Debug)]
pub enum Observation<'a> {
    /// Embeddings h, [B, vlm_dim].
    H(Cow<'a, [f32]>),
    /// Raw states [B, state_dim] and one task id per observation, through the model's encoder.
    State {
        /// `[B, state_dim]` raw states, row-major.
        states: Cow<'a, [f32]>,
        /// `[B]` task ids (each below the encoder's `num_tasks` for a multi-task encoder).
        tasks: Cow<'a, [usize]>,
    },
    /// The raw state when its length fits the model's encoder, else h (the rule of `nina sample
    /// --obs` and the browser's `sample(obs, ...)`); `tasks` as for `State`.
    Either {
        /// `[B, state_dim]` raw states or `[B, vlm_dim]` embeddings, told apart by length.
        values: Cow<'a, [f32]>,
        /// `[B]` task ids, used only when `values` are raw states.
        tasks: Cow<'a, [usize]>,
    },
}

/// Where the base noise of a sampling request comes from.
#[derive(Clone, Debug)]
pub enum Noise<'a> {
    /// A fresh ChaCha8 stream for this seed: the same noise on every platform.
    Seed(u64),
    /// The caller's stream (a policy's own, or a server connection's; `reset` restarts it).
    Stream,
    /// Explicit base noise [B, n, T, D]; the temperature does not apply.
    Given(Cow<'a, [f32]>),
}

/// What to compute.
#[derive(Clone, Debug)]
pub enum Work<'a> {
    /// x = flow^-1(z | h), z ~ N(0, temperature^2 I) or given; actions clamped to [-1, 1] when
    /// `clamp` (the reference's final clamp); log p of the unclamped x when `log_prob`.
    Sample {
        /// Where the base noise z comes from.
        noise: Noise<'a>,
        /// Scales drawn noise (z ~ N(0, temperature^2 I)); must be valid even for given noise.
        temperature: f32,
        /// Whether the actions are clamped to [-1, 1].
        clamp: bool,
        /// Whether log p of the unclamped samples is returned (only NinA flows have one).
        log_prob: bool,
    },
    /// log p(actions | h) for chunks [B, n, T, D].
    LogProb {
        /// The chunks to score, `[B, n, T, D]` flattened.
        actions: Cow<'a, [f32]>,
    },
    /// z = flow(actions | h), with log p.
    Latent {
        /// The chunks to map to the latent, `[B, n, T, D]` flattened.
        actions: Cow<'a, [f32]>,
    },
}

/// How a front end names each input in its messages (a field, a flag, an argument), so an error
/// names what the user typed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InputNames {
    /// The embeddings h.
    pub h: &'static str,
    /// The raw observation states.
    pub obs: &'static str,
    /// The task ids.
    pub task: &'static str,
    /// The observation count B.
    pub batch: &'static str,
    /// The sample count n.
    pub samples: &'static str,
    /// The sampling temperature.
    pub temperature: &'static str,
    /// Given base noise z.
    pub noise: &'static str,
    /// Given action chunks (for log p or the latent).
    pub actions: &'static str,
    /// The request for log p alongside samples.
    pub log_prob: &'static str,
}

impl InputNames {
    /// The runtime's own argument names (and the Python binding's).
    pub const API: InputNames = InputNames {
        h: "h",
        obs: "obs",
        task: "task",
        batch: "batch",
        samples: "n",
        temperature: "temperature",
        noise: "z",
        actions: "actions",
        log_prob: "log_prob",
    };
    /// The fields of `nina serve`'s requests (docs/protocol.md).
    pub const SERVER: InputNames = InputNames {
        h: "h",
        obs: "obs",
        task: "task",
        batch: "batch",
        samples: "num_samples",
        temperature: "temperature",
        noise: "noise",
        actions: "actions",
        log_prob: "return_log_prob",
    };
    /// The flags of `nina sample` and `nina infer`.
    pub const CLI: InputNames = InputNames {
        h: "--obs",
        obs: "--obs",
        task: "--task",
        batch: "--input (h)",
        samples: "--n",
        temperature: "--temperature",
        noise: "--input (z)",
        actions: "--input (actions)",
        log_prob: "log p",
    };
}

/// One request to a policy.
#[derive(Clone, Debug)]
pub struct Request<'a> {
    /// The observations, as embeddings or raw states.
    pub obs: Observation<'a>,
    /// B, the observations in `obs`.
    pub n_obs: usize,
    /// n, samples (or given chunks) per observation; `None` for as many as the given noise or
    /// chunks hold (`Rules::sample_count`: a whole number of chunks per observation, or an error
    /// naming the array).
    pub n_samples: Option<usize>,
    /// What to compute.
    pub work: Work<'a>,
    /// How errors name the inputs (the front end's spelling).
    pub names: InputNames,
}

impl<'a> Request<'a> {
    /// `n_samples` chunks for each of `n_obs` embeddings, from the policy's own noise stream at
    /// temperature 1, clamped, with log p (`with_noise`, `with_temperature` and the other builders
    /// change those).
    pub fn sample(h: impl Into<Cow<'a, [f32]>>, n_obs: usize, n_samples: usize) -> Self {
        Request {
            obs: Observation::H(h.into()),
            n_obs,
            n_samples: Some(n_samples),
            work: Work::Sample {
                noise: Noise::Stream,
                temperature: 1.0,
                clamp: true,
                log_prob: true,
            },
            names: InputNames::API,
        }
    }

    /// Sampling from the base noise `z` ([B, n, T, D]; n is what it holds) given embeddings h: the
    /// temperature does not apply.
    pub fn given_noise(
        h: impl Into<Cow<'a, [f32]>>,
        n_obs: usize,
        z: impl Into<Cow<'a, [f32]>>,
    ) -> Self {
        Request {
            n_samples: None,
            ..Self::sample(h, n_obs, 0).with_noise(Noise::Given(z.into()))
        }
    }

    /// log p of `actions` ([B, n, T, D]; n is what it holds) given embeddings h.
    pub fn log_prob(
        h: impl Into<Cow<'a, [f32]>>,
        n_obs: usize,
        actions: impl Into<Cow<'a, [f32]>>,
    ) -> Self {
        Request {
            obs: Observation::H(h.into()),
            n_obs,
            n_samples: None,
            work: Work::LogProb {
                actions: actions.into(),
            },
            names: InputNames::API,
        }
    }

    /// The latent z of `actions` (and log p) given embeddings h; n as for `log_prob`.
    pub fn latent(
        h: impl Into<Cow<'a, [f32]>>,
        n_obs: usize,
        actions: impl Into<Cow<'a, [f32]>>,
    ) -> Self {
        Request {
            work: Work::Latent {
                actions: actions.into(),
            },
            ..Self::log_prob(h, n_obs, Vec::new())
        }
    }

    /// Replaces the observations.
    pub fn with_obs(mut self, obs: Observation<'a>) -> Self {
        self.obs = obs;
        self
    }

    /// Sets the noise source (sampling requests).
    pub fn with_noise(mut self, n: Noise<'a>) -> Self {
        if let Work::Sample { noise, .. } = &mut self.work {
            *noise = n;
        }
        self
    }

    /// Sets the temperature (sampling requests).
    pub fn with_temperature(mut self, t: f32) -> Self {
        if let Work::Sample { temperature, .. } = &mut self.work {
            *temperature = t;
        }
        self
    }

    /// Turns the final clamp on or off (sampling requests).
    pub fn with_clamp(mut self, on: bool) -> Self {
        if let Work::Sample { clamp, .. } = &mut self.work {
            *clamp = on;
        }
        self
    }

    /// Asks for log p alongside the samples, or not (sampling requests).
    pub fn with_log_prob(mut self, on: bool) -> Self {
        if let Work::Sample { log_prob, .. } = &mut self.work {
            *log_prob = on;
        }
        self
    }

    /// Sets how errors name the inputs (e.g. [`InputNames::SERVER`], [`InputNames::CLI`]).
    pub fn with_names(mut self, names: InputNames) -> Self {
        self.names = names;
        self
    }
}
