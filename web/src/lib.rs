//! nina-web: NinA flow policies in a web page (docs/web-api.md). WebGPU runs the same fused WGSL kernels
//! as native; without it the same hand-written CPU path runs in wasm, and `backendInfo()` says why.
//! Every call goes through the runtime's policy layer (the same rules, limits and messages as the
//! CLI, the server and Python); the binding only awaits the GPU between its two steps. No burn in
//! this build: only the runtime's loaders and fast paths.

mod adapter;
mod js;
mod probe;

use adapter::{browser_adapter, describe, webgpu, BrowserAdapter};
use js::{js_err, now_ms, to_js};
use js_sys::{Float32Array, Promise};
use nina_runtime::policy::auto::{self, AutoRule, Device};
use nina_runtime::policy::BackendChoice;
use nina_runtime::policy::{BackendInfo, ExecStats, PathKind};
use nina_runtime::policy::{InputNames, Loaded, Noise, Observation, Output, Request, Target, Work};
use nina_runtime::{FlowConfig, NinaModel, Policy};
use probe::{NinaProbe, MAX_PROBE_FLOATS};
use serde::Serialize;
use std::cell::{Cell, RefCell, RefMut};
use std::rc::Rc;
use std::sync::Arc;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

#[wasm_bindgen(start)]
pub fn start() {
    console_error_panic_hook::set_once();
}

/// The package's own version, build profile and SIMD level: `{ nina, profile, simd }` (`simd`:
/// `relaxed-simd` for pkg-relaxed/, whose GEMM tiles fuse multiply-adds, `simd128` for pkg/).
#[wasm_bindgen(js_name = buildInfo)]
pub fn build_info() -> JsValue {
    let simd = if cfg!(target_feature = "relaxed-simd") && cfg!(target_feature = "atomics") {
        "relaxed-simd+threads"
    } else if cfg!(target_feature = "relaxed-simd") {
        "relaxed-simd"
    } else if cfg!(target_feature = "simd128") {
        "simd128"
    } else {
        "none"
    };
    to_js(&serde_json::json!({
        "nina": env!("CARGO_PKG_VERSION"),
        "profile": if cfg!(debug_assertions) { "debug" } else { "wasm-release" },
        "simd": simd,
    }))
}

/// The package's version: the workspace's, so the same as `nina --version`, `nina.__version__` (Python)
/// and the npm package's `version` (tests/run.sh checks all of them).
#[wasm_bindgen]
pub fn version() -> String {
    env!("CARGO_PKG_VERSION").to_string()
}

/// Whether this build shares its memory between threads (web/build.sh's pkg-threads/): then a Web
/// Worker given this module and its memory can serve as the CPU path's helper (`serveAsHelper`).
#[wasm_bindgen(js_name = sharedMemory)]
pub fn shared_memory() -> bool {
    cfg!(target_feature = "atomics")
}

/// Makes the calling Web Worker a helper of the CPU path, for ever (its event loop blocks here; the
/// CPU path splits each large product of a call between the page's thread and a free helper). In a
/// build without shared memory it returns at once and nothing changes (`sharedMemory()` is false).
#[wasm_bindgen(js_name = serveAsHelper)]
pub fn serve_as_helper() {
    nina_runtime::exec::cpu::serve_as_helper();
}

/// Products' halves the page's helpers have run so far (0 in a build without shared memory): what
/// shows a helper really took part, since a call run alone gives the same bits.
#[wasm_bindgen(js_name = helperJobs)]
pub fn helper_jobs() -> usize {
    nina_runtime::exec::cpu::helper_jobs()
}

/// Helpers free for the next call (0 in a build without shared memory).
#[wasm_bindgen(js_name = freeHelpers)]
pub fn free_helpers() -> usize {
    nina_runtime::exec::cpu::free_helpers()
}

#[derive(Serialize)]
struct Info<'a> {
    path: &'a str,
    adapter: Option<&'a nina_runtime::policy::AdapterInfo>,
    /// What the browser says about its adapter (also when the CPU path was chosen over it).
    browser_adapter: Option<&'a BrowserAdapter>,
    fallback_reason: Option<&'a str>,
    description: String,
}

/// A loaded policy.
#[wasm_bindgen]
pub struct NinaPolicy {
    inner: Rc<RefCell<Policy>>,
    browser: Option<BrowserAdapter>,
    /// Why `auto` kept the path it kept, when it timed both.
    auto_note: Option<String>,
    load_ms: f64,
    setup_ms: f64,
    /// What does not change after binding, read without touching the policy (so a getter never
    /// meets a call in flight).
    fixed: Fixed,
    /// Device work of the last finished call.
    stats: Rc<Cell<ExecStats>>,
}

struct Fixed {
    backend: BackendInfo,
    config: FlowConfig,
    /// The runtime's one description of the policy (`Policy::describe`): the getters read it.
    description: serde_json::Value,
    model: Option<Arc<NinaModel>>,
}

impl Fixed {
    fn of(p: &Policy) -> Fixed {
        Fixed {
            backend: p.backend().clone(),
            config: p.config().clone(),
            description: p.describe(),
            model: p.model().cloned(),
        }
    }
}

/// One call at a time per policy: a second call while one is awaited is refused, not a panic. The
/// borrow is held across the call's await on purpose (it is what makes a second call busy), hence the
/// `await_holding_refcell_ref` allowances on the calls.
fn lock(inner: &Rc<RefCell<Policy>>) -> Result<RefMut<'_, Policy>, JsValue> {
    inner.try_borrow_mut().map_err(|_| {
        js_err("this policy is busy with another call: await it before the next (one call at a time per policy)")
    })
}

fn choice_of(backend: &str) -> Result<BackendChoice, JsValue> {
    let choice: BackendChoice = backend.parse().map_err(|_| {
        js_err(format!(
            "unknown backend `{backend}` (the browser build has auto, webgpu, cpu)"
        ))
    })?;
    match choice {
        BackendChoice::Auto | BackendChoice::Path(PathKind::Cpu | PathKind::Wgsl) => Ok(choice),
        BackendChoice::Path(other) => Err(js_err(format!(
            "backend `{other}` is not in the browser build (auto, webgpu, cpu)"
        ))),
    }
}

/// Binds a model to the path `choice` names; `t0` is when the whole load began (for `loadMs`).
async fn bind(
    model: Arc<NinaModel>,
    choice: BackendChoice,
    t0: f64,
) -> Result<NinaPolicy, JsValue> {
    let browser = browser_adapter().await;
    let t1 = now_ms();
    let (policy, auto_note) = match choice {
        BackendChoice::Path(PathKind::Wgsl) => {
            let p = on_gpu(model)
                .await
                .map_err(|r| js_err(format!("WebGPU unavailable: {r}")))?;
            (p, None)
        }
        BackendChoice::Auto => {
            // The runtime's one `auto` rule, in its browser option: the device is the page's, and a
            // software or fallback adapter (which only the page's adapter info shows) is no device.
            let device = match &browser {
                Err(reason) => Device::Absent(reason.clone()),
                Ok(a) => match a.software() {
                    Some(sw) => Device::Absent(format!("{sw}: not chosen automatically, the CPU path in wasm is faster than a software rasteriser (choose webgpu to use it anyway)")),
                    None => match webgpu().await {
                        Ok(g) => Device::Gpu(g),
                        Err(reason) => Device::Absent(reason),
                    },
                },
            };
            let rule = AutoRule::Faster { calls: 5, now_ms };
            let c = auto::choose(model, device, Some(1), rule)
                .await
                .map_err(js_err)?;
            (c.policy, c.note)
        }
        _ => (
            Policy::on(
                model,
                Target::Cpu {
                    threads: 1,
                    fallback_reason: None,
                },
            )
            .map_err(js_err)?,
            None,
        ),
    };
    let setup_ms = now_ms() - t1;
    Ok(NinaPolicy {
        fixed: Fixed::of(&policy),
        stats: Rc::new(Cell::new(ExecStats::default())),
        inner: Rc::new(RefCell::new(policy)),
        browser: browser.ok(),
        auto_note,
        load_ms: now_ms() - t0,
        setup_ms,
    })
}

fn samples_result(o: Output, ms: f64) -> JsValue {
    let obj = js_sys::Object::new();
    let lp = o.log_prob.unwrap_or_default();
    let _ = js_sys::Reflect::set(&obj, &"actions".into(), &Float32Array::from(&o.values[..]));
    let _ = js_sys::Reflect::set(&obj, &"logProb".into(), &Float32Array::from(&lp[..]));
    let _ = js_sys::Reflect::set(&obj, &"ms".into(), &JsValue::from_f64(ms));
    obj.into()
}

/// The page's seed is a JS number: a non-negative integer up to 2^53 - 1 (what a Number holds
/// exactly); the same u64 as native from there on.
fn seed_of(seed: f64) -> Result<u64, JsValue> {
    if seed >= 0.0 && seed.fract() == 0.0 && seed <= 9_007_199_254_740_991.0 {
        Ok(seed as u64)
    } else {
        Err(js_err(format!(
            "input `seed`: must be a non-negative integer up to 2^53 - 1, got {seed}"
        )))
    }
}

/// A sampling request for one observation (the raw state when it fits the encoder, else h) as the
/// page's calls make it; `n: None` for as many chunks as given noise holds.
fn request<'a>(
    obs: &'a [f32],
    task: u32,
    n: Option<usize>,
    temperature: f32,
    noise: Noise<'a>,
    clamp: bool,
) -> Request<'a> {
    Request {
        obs: Observation::Either {
            values: obs.into(),
            tasks: vec![task as usize].into(),
        },
        n_obs: 1,
        n_samples: n,
        work: Work::Sample {
            noise,
            temperature,
            clamp,
            log_prob: true,
        },
        names: InputNames::API,
    }
}

#[wasm_bindgen]
impl NinaPolicy {
    /// Loads a model (our safetensors format) and binds a backend: 'auto' | 'webgpu' | 'cpu' (the
    /// runtime's backend names). 'auto' never picks a software or fallback adapter, and where a
    /// hardware adapter is there it times a few warm calls of both paths and keeps the faster.
    /// Pipelines compile (and run once) here, not on the first sample.
    /// `config`: a reference checkpoint's config.json text (as the CLI's `--config` and Python's
    /// `config=`), for a state_dict without an embedded config.
    pub fn load(bytes: Vec<u8>, backend: String, config: Option<String>) -> Promise {
        future_to_promise(async move {
            let t0 = now_ms();
            let choice = choice_of(&backend)?;
            let config = match config {
                Some(text) => Some(FlowConfig::from_json(&text).map_err(js_err)?),
                None => None,
            };
            let model = Loaded::from_bytes("<model bytes>", bytes, config)
                .and_then(|l| l.into_nina("the browser binding"))
                .map_err(js_err)?;
            bind(Arc::new(model), choice, t0).await.map(Into::into)
        })
    }

    /// A preset at the paper's size with seeded random weights (the runtime's `NinaModel::random`,
    /// as `nina bench` and `nina sample --model nina-mlp` make it): `name` is 'nina-mlp' or
    /// 'nina-transformer', `seed` a non-negative integer up to 2^53 - 1, `backend` as in `load`.
    /// The observation is h (vlm_dim = 1024 values); presets have no encoder.
    pub fn preset(name: String, seed: f64, backend: String) -> Promise {
        future_to_promise(async move {
            let t0 = now_ms();
            let choice = choice_of(&backend)?;
            let seed = seed_of(seed)?;
            let model = NinaModel::preset(&name, seed)
                .unwrap_or_else(|| Err(NinaModel::unknown_preset(&name)))
                .map_err(js_err)?;
            bind(Arc::new(model), choice, t0).await.map(Into::into)
        })
    }

    /// The same model on another backend ('auto' | 'webgpu' | 'cpu'): a new policy (this one is
    /// untouched), without parsing the file or generating the weights again.
    #[wasm_bindgen(js_name = withBackend)]
    pub fn with_backend(&self, backend: String) -> Promise {
        let model = self.fixed.model.clone();
        future_to_promise(async move {
            let t0 = now_ms();
            let choice = choice_of(&backend)?;
            let model = model.ok_or_else(|| js_err("this policy holds no NinA model"))?;
            bind(model, choice, t0).await.map(Into::into)
        })
    }

    /// Median ms of `iters` bare submit-and-readback round trips (shaders/probe.wgsl: upload one
    /// chunk's worth of floats, one trivial dispatch, read it back) on the WebGPU device this policy
    /// runs on: the yardstick for a sample call's latency. Resolves to null on the CPU path.
    #[wasm_bindgen(js_name = bareRoundTripMs)]
    pub fn bare_round_trip_ms(&self, iters: u32) -> Promise {
        let (on_gpu, n) = (
            self.fixed.backend.path == PathKind::Wgsl,
            self.fixed.config.flat_dim(),
        );
        future_to_promise(async move {
            let gpu = adapter::opened();
            let (true, Some(gpu)) = (on_gpu, gpu) else {
                return Ok(JsValue::NULL);
            };
            let probe = nina_runtime::exec::wgsl::Probe::new(gpu, n)
                .await
                .map_err(js_err)?;
            let x = vec![0.5f32; n];
            probe.run(&x).await.map_err(js_err)?; // warm-up
            let mut t = Vec::with_capacity(iters.max(1) as usize);
            for _ in 0..iters.max(1) {
                let t0 = now_ms();
                let y = probe.run(&x).await.map_err(js_err)?;
                t.push(now_ms() - t0);
                if y.iter().any(|&v| v != 1.5) {
                    return Err(js_err("the probe kernel returned a wrong result"));
                }
            }
            t.sort_by(f64::total_cmp);
            Ok(JsValue::from_f64(t[t.len() / 2]))
        })
    }

    #[wasm_bindgen(js_name = backendInfo)]
    pub fn backend_info(&self) -> JsValue {
        let info = &self.fixed.backend;
        let mut description = describe(info, self.browser.as_ref());
        if info.path == PathKind::Wgsl
            && self.browser.as_ref().is_some_and(|b| b.software.is_some())
        {
            description.push_str(", a software or fallback adapter: expect it to be slower than the CPU path in wasm");
        }
        if let Some(n) = &self.auto_note {
            description = format!("{description}; {n}");
        }
        to_js(&Info {
            path: info.path.as_str(),
            adapter: info.adapter.as_ref(),
            browser_adapter: self.browser.as_ref(),
            fallback_reason: info.fallback_reason.as_deref(),
            description,
        })
    }

    pub fn config(&self) -> JsValue {
        to_js(&self.fixed.description["config"])
    }

    #[wasm_bindgen(js_name = modelCard)]
    pub fn model_card(&self) -> JsValue {
        to_js(&self.fixed.description["model_card"])
    }

    pub fn encoder(&self) -> JsValue {
        to_js(&self.fixed.description["encoder"])
    }

    /// The runtime's description of the policy, as `nina info --json` and Python's `info` start
    /// from it: kind, params, trainable_params, encoder_params, format, tensors, unused_tensors,
    /// action_stats, model_card, source, config, encoder.
    pub fn describe(&self) -> JsValue {
        to_js(&self.fixed.description)
    }

    /// Milliseconds from the call of `load` / `preset` / `withBackend` to the bound policy (parse
    /// or weight generation, then `setupMs`).
    #[wasm_bindgen(js_name = loadMs)]
    pub fn load_ms(&self) -> f64 {
        self.load_ms
    }

    /// Milliseconds spent building the execution path alone: weight packing and upload, pipeline
    /// compile and the warm-up dispatch (and, for 'auto' on a hardware adapter, its timing of both
    /// paths). What `nina bench` calls setup_ms.
    #[wasm_bindgen(js_name = setupMs)]
    pub fn setup_ms(&self) -> f64 {
        self.setup_ms
    }

    /// Parameters and provenance: `{ params, source }` (`source`: e.g. "preset nina-mlp, seeded
    /// random weights (seed 0)", or null for a file).
    #[wasm_bindgen(js_name = modelInfo)]
    pub fn model_info(&self) -> JsValue {
        let d = &self.fixed.description;
        to_js(&serde_json::json!({ "params": d["params"], "source": d["source"] }))
    }

    /// Device work of the last call: `{ dispatches, submissions }` (0 on the CPU path).
    #[wasm_bindgen(js_name = lastStats)]
    pub fn last_stats(&self) -> JsValue {
        to_js(&self.stats.get())
    }

    /// A bare round-trip probe of `floats` values each way on this policy's WebGPU device (see
    /// `NinaProbe`); resolves to null on the CPU path.
    pub fn probe(&self, floats: u32) -> Promise {
        let on_gpu = self.fixed.backend.path == PathKind::Wgsl;
        future_to_promise(async move {
            if floats == 0 || floats > MAX_PROBE_FLOATS {
                return Err(js_err(format!(
                    "input `floats`: must be 1 to {MAX_PROBE_FLOATS}, got {floats}"
                )));
            }
            let gpu = adapter::opened();
            let (true, Some(gpu)) = (on_gpu, gpu) else {
                return Ok(JsValue::NULL);
            };
            let t0 = now_ms();
            let probe = nina_runtime::exec::wgsl::Probe::new(gpu, floats as usize)
                .await
                .map_err(js_err)?;
            // Distinct values, so a misplaced or stale element shows in maxAbsDiff.
            let x: Vec<f32> = (0..floats).map(|i| (i % 251) as f32 / 64.0 - 2.0).collect();
            Ok(NinaProbe {
                probe: Rc::new(probe),
                x: Rc::new(x),
                setup_ms: now_ms() - t0,
            }
            .into())
        })
    }

    /// n chunks for one observation, z ~ N(0, temperature^2) from ChaCha8(seed) (as native).
    #[allow(clippy::await_holding_refcell_ref)]
    pub fn sample(&self, obs: Vec<f32>, task: u32, n: u32, temperature: f32, seed: f64) -> Promise {
        let (inner, stats) = (self.inner.clone(), self.stats.clone());
        future_to_promise(async move {
            let t0 = now_ms();
            let seed = seed_of(seed)?;
            let mut p = lock(&inner)?;
            let req = request(
                &obs,
                task,
                Some(n as usize),
                temperature,
                Noise::Seed(seed),
                true,
            );
            let out = run(&mut p, &stats, req).await?;
            Ok(samples_result(out, now_ms() - t0))
        })
    }

    /// Chunks for caller-supplied base noise z (n * T * D values); clamp=false gives the raw inverse.
    #[wasm_bindgen(js_name = sampleWithNoise)]
    #[allow(clippy::await_holding_refcell_ref)]
    pub fn sample_with_noise(&self, obs: Vec<f32>, task: u32, z: Vec<f32>, clamp: bool) -> Promise {
        let (inner, stats) = (self.inner.clone(), self.stats.clone());
        future_to_promise(async move {
            let t0 = now_ms();
            let mut p = lock(&inner)?;
            let req = request(
                &obs,
                task,
                None,
                1.0,
                Noise::Given(z.as_slice().into()),
                clamp,
            );
            let out = run(&mut p, &stats, req).await?;
            Ok(samples_result(out, now_ms() - t0))
        })
    }

    /// log p(actions | obs) for n chunks of one observation.
    #[wasm_bindgen(js_name = logProb)]
    #[allow(clippy::await_holding_refcell_ref)]
    pub fn log_prob(&self, obs: Vec<f32>, task: u32, actions: Vec<f32>) -> Promise {
        let (inner, stats) = (self.inner.clone(), self.stats.clone());
        future_to_promise(async move {
            let mut p = lock(&inner)?;
            let req = Request {
                work: Work::LogProb {
                    actions: actions.as_slice().into(),
                },
                ..request(&obs, task, None, 1.0, Noise::Stream, false)
            };
            let out = run(&mut p, &stats, req).await?;
            Ok(Float32Array::from(&out.log_prob.unwrap_or_default()[..]).into())
        })
    }
}

/// One request through the policy layer, recording the call's device work.
async fn run(p: &mut Policy, stats: &Cell<ExecStats>, req: Request<'_>) -> Result<Output, JsValue> {
    let out = p.run_async(req).await;
    stats.set(p.stats());
    out.map_err(js_err)
}

async fn on_gpu(model: Arc<NinaModel>) -> Result<Policy, String> {
    let g = webgpu().await?;
    Policy::on_device(model, g)
        .await
        .map_err(|e| format!("a kernel failed to compile: {e}"))
}
