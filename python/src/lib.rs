//! `nina._nina`: the Python binding of the runtime's policy layer (`nina_runtime::policy`), the one
//! front door every front end uses. A Python call builds a `Request` with the arrays it was given
//! (borrowed in place where the layout allows), hands it to `Policy::run` with the GIL released, and
//! moves the results into numpy. Every rule (lengths, finiteness, limits, the encoder, the noise, the
//! temperature, the clamp, non-finite results) is the runtime's, with the runtime's messages; the
//! binding only maps Python shapes onto the request's counts. See docs/python.md.
//!
//! Why this file is long (about 650 lines): `Policy`'s Python methods are one `#[pymethods]` block
//! (pyo3 allows one per class without its `multiple-pymethods` feature, which costs a registry
//! dependency); array conversion (arrays.rs), errors (errors.rs) and the unit maps (units.rs) live
//! in their own files.

mod arrays;
mod errors;
mod units;

use arrays::{floats, tasks, to_numpy, Floats};
use nina_runtime::model::ActionStats;
use nina_runtime::policy::BackendChoice;
use nina_runtime::policy::PathKind;
use nina_runtime::policy::{
    InputNames, Limits, Loaded, Noise, Observation, Output, Policy, Request, Target, Work,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::borrow::Cow;
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, PoisonError};

/// How the binding names its arguments in messages: the runtime's own names (`h`, `obs`, `task`, `n`,
/// `z`, `actions`), which are also the Python keyword names.
const NAMES: InputNames = InputNames::API;

/// A loaded policy. Safe to share between threads: calls on one policy take its lock (two threads on
/// one policy run one after the other), and the GIL is released while the model runs (two policies
/// run in parallel).
#[pyclass(frozen, module = "nina", name = "Policy")]
struct PyPolicy {
    inner: Mutex<Policy>,
    spec: String,
    backend: String,
    adapter: Option<String>,
    kind: &'static str,
    density: bool,
    /// T, D, vlm_dim, and the encoder's state_dim.
    t: usize,
    d: usize,
    vlm_dim: usize,
    state_dim: Option<usize>,
    config_json: String,
    encoder_json: Option<String>,
    card_json: Option<String>,
    info_json: String,
    /// The model's action statistics, parsed once (an error is raised when they are used).
    stats: Result<Option<ActionStats>, String>,
}

/// The observations of a call, as read from Python.
struct Obs<'py> {
    values: Floats<'py>,
    /// Raw states through the model's encoder (else embeddings h).
    state: bool,
    tasks: Vec<usize>,
    n_obs: usize,
    /// A 1-D observation: results drop the batch axis.
    single: bool,
}

impl Obs<'_> {
    fn observation(&self) -> Observation<'_> {
        let values = Cow::Borrowed(self.values.data());
        if self.state {
            Observation::State {
                states: values,
                tasks: Cow::Borrowed(&self.tasks),
            }
        } else {
            Observation::H(values)
        }
    }

    /// The batch axis of a result: [B] or nothing.
    fn lead(&self) -> Vec<usize> {
        if self.single {
            Vec::new()
        } else {
            vec![self.n_obs]
        }
    }
}

/// Given chunks (noise z or actions), with their shape read against the observations.
struct Chunks<'py> {
    values: Floats<'py>,
    n_samples: usize,
    shape: Vec<usize>,
}

fn json<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

impl PyPolicy {
    fn wrap(policy: Policy, spec: String) -> PyResult<Self> {
        let cfg = policy.config().clone();
        let b = policy.backend();
        let backend = b.to_string();
        let adapter = b.adapter.as_ref().map(|a| a.to_string());
        let mut desc = policy.describe();
        desc["path"] = b.path.as_str().into();
        desc["adapter"] = adapter.clone().into();
        let info_json = desc.to_string();
        let enc = policy.encoder().map(|e| &e.config);
        let ser = |e: serde_json::Error| pyo3::exceptions::PyRuntimeError::new_err(e.to_string());
        Ok(PyPolicy {
            spec,
            adapter,
            kind: policy.kind().as_str(),
            density: policy.kind().has_density(),
            t: cfg.act_window_size,
            d: cfg.action_dim,
            vlm_dim: cfg.vlm_dim,
            state_dim: enc.map(|e| e.state_dim),
            config_json: serde_json::to_string(&cfg).map_err(ser)?,
            encoder_json: enc.map(serde_json::to_string).transpose().map_err(ser)?,
            card_json: policy.info().model_card.as_ref().map(|c| c.to_string()),
            info_json,
            stats: policy.action_stats().map_err(|e| e.to_string()),
            backend,
            inner: Mutex::new(policy),
        })
    }

    fn lock(&self) -> MutexGuard<'_, Policy> {
        // A panic inside the runtime cannot leave the policy half-updated in a way that matters
        // (a request either ran or did not), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Runs a request with the GIL released.
    fn run(&self, py: Python<'_>, req: Request<'_>) -> PyResult<Output> {
        py.detach(|| self.lock().run(req))
            .map_err(|e| errors::to_py(py, e))
    }

    /// Reads `h` or `obs` (exactly one) and the task ids.
    fn obs<'py>(
        &self,
        py: Python<'py>,
        h: Option<&Bound<'py, PyAny>>,
        obs: Option<&Bound<'py, PyAny>>,
        task: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Obs<'py>> {
        let (name, x, state) = match (h, obs) {
            (Some(h), None) => (NAMES.h, h, false),
            (None, Some(o)) => (NAMES.obs, o, true),
            (Some(_), Some(_)) => {
                return Err(errors::input(
                    py,
                    NAMES.h,
                    "give either the embedding `h` or the raw state `obs`, not both",
                ))
            }
            (None, None) => {
                let what = match self.state_dim {
                    Some(s) => format!(
                        "give the raw state `obs` ({s} values) or the embedding `h` ({} values)",
                        self.vlm_dim
                    ),
                    None => format!(
                        "give the embedding `h` ({} values per observation)",
                        self.vlm_dim
                    ),
                };
                return Err(errors::input(py, NAMES.h, format!("missing: {what}")));
            }
        };
        let values = floats(name, x)?;
        let (n_obs, single) = match values.shape() {
            [_] => (1, true),
            [b, _] => (*b, false),
            s => {
                let width = match (state, self.state_dim) {
                    (true, Some(sd)) => sd.to_string(),
                    (true, None) => "state_dim".to_string(),
                    (false, _) => self.vlm_dim.to_string(),
                };
                return Err(errors::input(
                    py,
                    name,
                    format!("expected one observation [{width}] or a batch [B, {width}], got shape {s:?}"),
                ));
            }
        };
        let tasks = if state {
            tasks(py, task, n_obs)?
        } else {
            Vec::new()
        };
        Ok(Obs {
            values,
            state,
            tasks,
            n_obs,
            single,
        })
    }

    /// Reads chunks [B, n, T, D] or [B, T, D] (n = 1); without the B axis for a 1-D observation.
    fn chunks<'py>(
        &self,
        py: Python<'py>,
        name: &str,
        x: &Bound<'py, PyAny>,
        o: &Obs<'_>,
    ) -> PyResult<Chunks<'py>> {
        let values = floats(name, x)?;
        let s = values.shape().to_vec();
        let lead = usize::from(!o.single);
        let (t, d) = (self.t, self.d);
        let expected = || {
            if o.single {
                format!("expected [n, {t}, {d}] or [{t}, {d}] (one observation), got shape {s:?}")
            } else {
                format!(
                    "expected [B, n, {t}, {d}] or [B, {t}, {d}] with B = {} (the observations), got shape {s:?}",
                    o.n_obs
                )
            }
        };
        let n_samples = match s.len().checked_sub(lead) {
            Some(2) => 1,
            Some(3) => s[lead],
            _ => return Err(errors::input(py, name, expected())),
        };
        if (lead == 1 && s[0] != o.n_obs) || s[s.len() - 2..] != [t, d] {
            return Err(errors::input(py, name, expected()));
        }
        Ok(Chunks {
            values,
            n_samples,
            shape: s,
        })
    }

    fn map_units<'py>(
        &self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
        to_task: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let stats = match &self.stats {
            Ok(Some(s)) => s,
            Ok(None) => {
                return Err(errors::input(
                    py,
                    "action_stats",
                    "this model has none (no `nina.action_stats` in its file): its actions are in the flow's units",
                ))
            }
            Err(e) => return Err(errors::raise(py, errors::Class::Input, e.clone(), None)),
        };
        units::map(py, stats, actions, to_task)
    }

    /// log p (or, with `latent`, the latent) of the given chunks `actions`: the output and the
    /// chunks' shape.
    #[allow(clippy::too_many_arguments)]
    fn on_chunks<'py>(
        &self,
        py: Python<'py>,
        h: Option<&Bound<'py, PyAny>>,
        actions: Option<&Bound<'py, PyAny>>,
        obs: Option<&Bound<'py, PyAny>>,
        task: Option<&Bound<'py, PyAny>>,
        latent: bool,
    ) -> PyResult<(Output, Vec<usize>)> {
        let o = self.obs(py, h, obs, task)?;
        let a = actions.ok_or_else(|| {
            errors::input(py, NAMES.actions, "missing: give the chunks `actions`")
        })?;
        let c = self.chunks(py, NAMES.actions, a, &o)?;
        let actions = Cow::Borrowed(c.values.data());
        let req = Request {
            obs: o.observation(),
            n_obs: o.n_obs,
            n_samples: Some(c.n_samples),
            work: if latent {
                Work::Latent { actions }
            } else {
                Work::LogProb { actions }
            },
            names: NAMES,
        };
        Ok((self.run(py, req)?, c.shape))
    }

    fn log_prob_array<'py>(
        &self,
        py: Python<'py>,
        out: &mut Output,
        shape: Vec<usize>,
    ) -> PyResult<Option<Bound<'py, PyAny>>> {
        match out.log_prob.take() {
            Some(lp) => Ok(Some(to_numpy(py, lp, shape)?.into_any())),
            None => Ok(None),
        }
    }
}

#[pymethods]
impl PyPolicy {
    /// Sample action chunks: n per observation, base noise z ~ N(0, temperature^2 I) from a fresh
    /// stream for `seed`, or from the policy's own stream when `seed` is None (`reset(seed)`
    /// restarts it). Returns (actions, log_prob): [B, n, T, D] and [B, n] for h / obs [B, dim],
    /// [n, T, D] and [n] for a 1-D observation; float32. Actions are clamped to [-1, 1] unless
    /// clamp=False; log p is that of the unclamped sample (None for a policy without a density).
    #[pyo3(signature = (h=None, *, obs=None, task=None, n=1, seed=None, temperature=1.0, clamp=true))]
    #[allow(clippy::too_many_arguments)]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        h: Option<&Bound<'py, PyAny>>,
        obs: Option<&Bound<'py, PyAny>>,
        task: Option<&Bound<'py, PyAny>>,
        n: usize,
        seed: Option<u64>,
        temperature: f32,
        clamp: bool,
    ) -> PyResult<(Bound<'py, PyAny>, Option<Bound<'py, PyAny>>)> {
        let o = self.obs(py, h, obs, task)?;
        let req = Request {
            obs: o.observation(),
            n_obs: o.n_obs,
            n_samples: Some(n),
            work: Work::Sample {
                noise: seed.map_or(Noise::Stream, Noise::Seed),
                temperature,
                clamp,
                log_prob: self.density,
            },
            names: NAMES,
        };
        let mut out = self.run(py, req)?;
        let mut shape = o.lead();
        shape.push(n);
        let lp = self.log_prob_array(py, &mut out, shape.clone())?;
        shape.extend([self.t, self.d]);
        Ok((to_numpy(py, out.values, shape)?.into_any(), lp))
    }

    /// The base noise `sample(seed=seed, n=n, temperature=temperature)` draws for `rows` observations
    /// ([rows, n, T, D]; [n, T, D] for rows=None, one 1-D observation), float32: seeded requests merged
    /// into one `sample_with_noise` call give the chunks each would have given alone. The request
    /// limits and the temperature are checked first.
    #[pyo3(signature = (seed, *, n=1, rows=None, temperature=1.0))]
    fn noise<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        n: usize,
        rows: Option<usize>,
        temperature: f32,
    ) -> PyResult<Bound<'py, PyAny>> {
        let z = self
            .lock()
            .base_noise(seed, rows.unwrap_or(1), n, temperature, &NAMES)
            .map_err(|e| errors::to_py(py, e))?;
        let mut shape: Vec<usize> = rows.into_iter().collect();
        shape.extend([n, self.t, self.d]);
        Ok(to_numpy(py, z, shape)?.into_any())
    }

    /// Actions for given base noise z: [B, n, T, D] or [B, T, D] (n = 1), or without the B axis for
    /// a 1-D observation. The result has z's shape, float32; clamped to [-1, 1] unless clamp=False.
    /// With return_log_prob=True, returns (actions, log_prob) with log_prob of z's shape less (T, D).
    #[pyo3(signature = (h=None, z=None, *, obs=None, task=None, clamp=true, return_log_prob=false))]
    #[allow(clippy::too_many_arguments)]
    fn sample_with_noise<'py>(
        &self,
        py: Python<'py>,
        h: Option<&Bound<'py, PyAny>>,
        z: Option<&Bound<'py, PyAny>>,
        obs: Option<&Bound<'py, PyAny>>,
        task: Option<&Bound<'py, PyAny>>,
        clamp: bool,
        return_log_prob: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let o = self.obs(py, h, obs, task)?;
        let z =
            z.ok_or_else(|| errors::input(py, NAMES.noise, "missing: give the base noise `z`"))?;
        let c = self.chunks(py, NAMES.noise, z, &o)?;
        let want_lp = return_log_prob && self.density;
        let req = Request {
            obs: o.observation(),
            n_obs: o.n_obs,
            n_samples: Some(c.n_samples),
            work: Work::Sample {
                noise: Noise::Given(Cow::Borrowed(c.values.data())),
                temperature: 1.0,
                clamp,
                log_prob: want_lp,
            },
            names: NAMES,
        };
        let mut out = self.run(py, req)?;
        let lp_shape = c.shape[..c.shape.len() - 2].to_vec();
        let lp = self.log_prob_array(py, &mut out, lp_shape)?;
        let actions = to_numpy(py, out.values, c.shape)?.into_any();
        if !return_log_prob {
            return Ok(actions);
        }
        let lp = lp.unwrap_or_else(|| py.None().into_bound(py));
        Ok((actions, lp).into_pyobject(py)?.into_any())
    }

    /// log p(actions | h) in nats for chunks [B, n, T, D] or [B, T, D] (without B for a 1-D
    /// observation): float32 of the chunks' shape less (T, D).
    #[pyo3(signature = (h=None, actions=None, *, obs=None, task=None))]
    fn log_prob<'py>(
        &self,
        py: Python<'py>,
        h: Option<&Bound<'py, PyAny>>,
        actions: Option<&Bound<'py, PyAny>>,
        obs: Option<&Bound<'py, PyAny>>,
        task: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (mut out, chunks) = self.on_chunks(py, h, actions, obs, task, false)?;
        let shape = chunks[..chunks.len() - 2].to_vec();
        self.log_prob_array(py, &mut out, shape)?
            .ok_or_else(|| errors::input(py, NAMES.actions, "the policy returned no log p"))
    }

    /// The base-space point z = flow(actions | h), float32 of the chunks' shape.
    #[pyo3(signature = (h=None, actions=None, *, obs=None, task=None))]
    fn latent<'py>(
        &self,
        py: Python<'py>,
        h: Option<&Bound<'py, PyAny>>,
        actions: Option<&Bound<'py, PyAny>>,
        obs: Option<&Bound<'py, PyAny>>,
        task: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (out, shape) = self.on_chunks(py, h, actions, obs, task, true)?;
        Ok(to_numpy(py, out.values, shape)?.into_any())
    }

    /// Restarts the policy's own noise stream (what `sample(seed=None)` draws from) with `seed`.
    #[pyo3(signature = (seed=0))]
    fn reset(&self, py: Python<'_>, seed: u64) {
        py.detach(|| self.lock().reset(seed));
    }

    /// The path and adapter that produce this policy's results (and why, after a fallback), as
    /// `nina sample` prints it.
    #[getter]
    fn backend(&self) -> &str {
        &self.backend
    }

    /// The GPU adapter (None on the CPU paths).
    #[getter]
    fn adapter(&self) -> Option<&str> {
        self.adapter.as_deref()
    }

    /// `nina`, `flower` or `mse`.
    #[getter]
    fn kind(&self) -> &str {
        self.kind
    }

    /// The flow's hyperparameters (FlowConfig: act_window_size T, action_dim D, vlm_dim, ...).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json(py, &self.config_json)
    }

    /// The observation encoder's config (state_dim, num_tasks, ...), or None.
    #[getter]
    fn encoder<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        self.encoder_json
            .as_deref()
            .map(|s| json(py, s))
            .transpose()
    }

    /// The model card (name, data, training, metrics), or None.
    #[getter]
    fn card<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        self.card_json.as_deref().map(|s| json(py, s)).transpose()
    }

    /// Parameters, format, tensors, action statistics, source, path and adapter.
    #[getter]
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json(py, &self.info_json)
    }

    /// Actions from the flow's [-1, 1] to the task's units with the model's `action_stats` (any
    /// shape whose last axis is the action dimension D), float32; the runtime's one implementation
    /// (`ActionStats::to_task`). ValueError when the model has no action_stats.
    fn to_task_units<'py>(
        &self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.map_units(py, actions, true)
    }

    /// The inverse of `to_task_units`: the task's units to the flow's [-1, 1].
    fn to_flow_units<'py>(
        &self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.map_units(py, actions, false)
    }

    /// How to map actions from [-1, 1] to the task's units ({"low": [D], "high": [D]}), or None.
    #[getter]
    fn action_stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json(py, &self.info_json)?.get_item("action_stats")
    }

    /// What `nina.load` was given (a path or a preset name).
    #[getter]
    fn source(&self) -> &str {
        &self.spec
    }

    fn __repr__(&self) -> String {
        format!(
            "<nina.Policy {} ({}, T={}, D={}) on {}>",
            self.spec, self.kind, self.t, self.d, self.backend
        )
    }

    /// For python/bench.py: the wall time in microseconds of each of `runs` calls of the policy's
    /// `run` on `nina bench`'s request (one observation h, the given noise z [n, T, D], unclamped,
    /// with log p), timed in Rust with the GIL released: the Rust side of the Python overhead, in
    /// this build and this process.
    #[pyo3(signature = (h, z, runs=100))]
    fn _rust_times_us(
        &self,
        py: Python<'_>,
        h: &Bound<'_, PyAny>,
        z: &Bound<'_, PyAny>,
        runs: usize,
    ) -> PyResult<Vec<f64>> {
        let h = floats(NAMES.h, h)?;
        let z = floats(NAMES.noise, z)?;
        let n = z.data().len() / (self.t * self.d).max(1);
        let (h, z) = (h.data(), z.data());
        py.detach(|| {
            let mut p = self.lock();
            (0..runs.max(1))
                .map(|_| {
                    let req = Request::sample(h, 1, n)
                        .with_noise(Noise::Given(Cow::Borrowed(z)))
                        .with_clamp(false);
                    let t = std::time::Instant::now();
                    p.run(req)?;
                    Ok(t.elapsed().as_secs_f64() * 1e6)
                })
                .collect::<nina_runtime::Result<Vec<f64>>>()
        })
        .map_err(|e| errors::to_py(py, e))
    }

    /// For the tests of the zero-copy path: whether `x` would be read in place (a C-contiguous
    /// float32 numpy array) rather than converted.
    #[staticmethod]
    fn _borrows(x: &Bound<'_, PyAny>) -> PyResult<bool> {
        Ok(floats("x", x)?.borrowed())
    }
}

fn parse_limits(py: Python<'_>, d: Option<&Bound<'_, PyDict>>) -> PyResult<Limits> {
    // A refusal says how a Python caller raises the bounds (the CLI's fixed limits say nothing).
    let mut l = Limits::default().raised_by("nina.load(..., limits={...})");
    let Some(d) = d else {
        return Ok(l);
    };
    for (k, v) in d.iter() {
        let key: String = k.extract()?;
        let v: usize = v.extract()?;
        match key.as_str() {
            "max_obs" => l.max_obs = v,
            "max_samples" => l.max_samples = v,
            "max_rows" => l.max_rows = v,
            "max_result_bytes" => l.max_result_bytes = v,
            other => {
                return Err(errors::raise(
                    py,
                    errors::Class::Config,
                    format!("config field `limits`: unknown limit `{other}` (expected max_obs, max_samples, max_rows or max_result_bytes)"),
                    None,
                ))
            }
        }
    }
    Ok(l)
}

/// Opens a policy: a model file in our format, a reference state_dict (with `config`, or a
/// config.json beside it), a nina-train baseline (builds with the `burn` feature), or a preset name
/// (`nina-mlp`, `nina-transformer`: the paper's sizes with random weights from `seed`). `backend`:
/// `auto` (a hardware GPU adapter through the fused kernels if there is one, else the CPU path),
/// `cpu`, `wgpu`, or the burn paths where the build has them; `adapter` picks a GPU by name or `#N`.
#[pyfunction]
#[pyo3(signature = (path, backend="auto", config=None, *, adapter=None, seed=0, limits=None))]
fn load(
    py: Python<'_>,
    path: PathBuf,
    backend: &str,
    config: Option<PathBuf>,
    adapter: Option<String>,
    seed: u64,
    limits: Option<&Bound<'_, PyDict>>,
) -> PyResult<PyPolicy> {
    let spec = path
        .to_str()
        .ok_or_else(|| {
            errors::raise(
                py,
                errors::Class::Config,
                format!("config field `path`: {} is not valid UTF-8", path.display()),
                None,
            )
        })?
        .to_string();
    let choice: BackendChoice = backend.parse().map_err(|e| errors::to_py(py, e))?;
    if choice != BackendChoice::Path(PathKind::Cpu) {
        // What `nina` does before it starts: quiet Mesa's device-select layer on headless machines.
        nina_runtime::exec::wgsl::gpu::quiet_headless_vulkan();
    }
    let limits = parse_limits(py, limits)?;
    let target = Target::Backend {
        backend: choice,
        adapter,
    };
    let mut policy = py
        .detach(|| Policy::on(Loaded::open(&spec, config.as_deref(), seed)?, target))
        .map_err(|e| errors::to_py(py, e))?;
    policy.set_limits(limits);
    PyPolicy::wrap(policy, spec)
}

#[pymodule]
fn _nina(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<PyPolicy>()?;
    m.add_function(wrap_pyfunction!(load, m)?)?;
    m.add_function(wrap_pyfunction!(units::to_task_units, m)?)?;
    m.add_function(wrap_pyfunction!(units::to_flow_units, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    let build = PyDict::new(py);
    build.set_item(
        "profile",
        if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        },
    )?;
    build.set_item("burn", cfg!(feature = "burn"))?;
    build.set_item("pyo3", "0.30")?;
    m.add("BUILD", build)?;
    Ok(())
}
