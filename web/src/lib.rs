//! nina-web: NinA flow policies in a web page (docs/web-api.md). WebGPU runs the same fused WGSL kernels
//! as native; without it the same hand-written CPU path runs in wasm, and `backendInfo()` says why.
//! No burn in this build: only the runtime's loaders and fast paths.

use js_sys::{Float32Array, Promise};
use nina_runtime::exec::cpu::CpuExec;
use nina_runtime::exec::wgsl::{gpu::Gpu, WgslExec};
use nina_runtime::exec::{BackendInfo, Executor, ForwardOut, InverseOut, PathKind};
use nina_runtime::{io, NinaError, NinaModel};
use serde::Serialize;
use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

#[wasm_bindgen(start)]
pub fn start() {
    console_error_panic_hook::set_once();
}

thread_local! {
    /// One WebGPU device per page: a second request would fail or waste memory, and switching
    /// backends back and forth must not leak devices.
    static GPU: RefCell<Option<Arc<Gpu>>> = const { RefCell::new(None) };
}

fn now_ms() -> f64 {
    web_sys::window()
        .and_then(|w| w.performance())
        .map_or_else(js_sys::Date::now, |p| p.now())
}

fn js_err(e: impl std::fmt::Display) -> JsValue {
    JsError::new(&e.to_string()).into()
}

fn to_js<T: Serialize + ?Sized>(v: &T) -> JsValue {
    v.serialize(&serde_wasm_bindgen::Serializer::json_compatible())
        .unwrap_or(JsValue::NULL)
}

/// Why WebGPU is not usable here, or the device.
async fn webgpu() -> Result<Arc<Gpu>, String> {
    if let Some(g) = GPU.with(|g| g.borrow().clone()) {
        return Ok(g);
    }
    let has_gpu = web_sys::window()
        .map(|w| {
            js_sys::Reflect::get(&w.navigator(), &"gpu".into())
                .map(|v| !v.is_undefined())
                .unwrap_or(false)
        })
        .unwrap_or(false);
    if !has_gpu {
        return Err("navigator.gpu is not available".into());
    }
    let g = Gpu::request_default().await.map_err(|e| match e {
        NinaError::Backend { reason, .. } if reason.starts_with("no adapter") => {
            "no WebGPU adapter (requestAdapter() offered none)".to_string()
        }
        NinaError::Backend { reason, .. } => format!("device request failed: {reason}"),
        other => other.to_string(),
    })?;
    let g = Arc::new(g);
    GPU.with(|slot| *slot.borrow_mut() = Some(g.clone()));
    Ok(g)
}

enum Path {
    Gpu(WgslExec),
    Cpu(CpuExec),
}

struct Inner {
    model: NinaModel,
    path: Path,
    info: BackendInfo,
}

impl Inner {
    async fn inverse(&mut self, h: &[f32], z: &[f32], n: usize) -> Result<InverseOut, NinaError> {
        match &mut self.path {
            Path::Gpu(e) => e.inverse_async(h, 1, z, n).await,
            Path::Cpu(e) => e.inverse(h, 1, z, n),
        }
    }

    async fn forward(&mut self, h: &[f32], x: &[f32], n: usize) -> Result<ForwardOut, NinaError> {
        match &mut self.path {
            Path::Gpu(e) => e.forward_async(h, 1, x, n).await,
            Path::Cpu(e) => e.forward(h, 1, x, n),
        }
    }

    /// h for one observation: the embedding itself, or the raw state through the model's encoder.
    fn embedding(&self, obs: &[f32], task: usize) -> Result<Vec<f32>, NinaError> {
        let v = self.model.config.vlm_dim;
        match &self.model.encoder {
            Some(enc) if obs.len() == enc.config.state_dim => enc.encode(obs, &[task]),
            _ if obs.len() == v => Ok(obs.to_vec()),
            Some(enc) => Err(NinaError::Input {
                name: "obs".into(),
                reason: format!(
                    "expected the state ({} values) or h ({v} values), got {}",
                    enc.config.state_dim,
                    obs.len()
                ),
            }),
            None => Err(NinaError::Input {
                name: "obs".into(),
                reason: format!("expected h ({v} values), got {}", obs.len()),
            }),
        }
    }
}

#[derive(Serialize)]
struct Info<'a> {
    path: &'a str,
    adapter: Option<&'a nina_runtime::exec::AdapterInfo>,
    fallback_reason: Option<&'a str>,
    description: String,
}

fn describe(info: &BackendInfo) -> String {
    match (&info.adapter, info.path) {
        (Some(a), PathKind::Wgsl) if a.name.is_empty() => {
            "WebGPU: fused WGSL kernels on the browser's adapter (its name is not exposed)"
                .to_string()
        }
        (Some(a), PathKind::Wgsl) => format!(
            "WebGPU: fused WGSL kernels on {} ({})",
            a.name, a.device_type
        ),
        _ => match &info.fallback_reason {
            Some(r) => format!("CPU path in wasm (WebGPU not used: {r})"),
            None => "CPU path in wasm (chosen)".to_string(),
        },
    }
}

/// A loaded policy.
#[wasm_bindgen]
pub struct NinaPolicy {
    inner: Rc<RefCell<Inner>>,
    load_ms: f64,
}

fn samples_result(actions: Vec<f32>, log_prob: Vec<f32>, ms: f64) -> JsValue {
    let o = js_sys::Object::new();
    let _ = js_sys::Reflect::set(&o, &"actions".into(), &Float32Array::from(&actions[..]));
    let _ = js_sys::Reflect::set(&o, &"logProb".into(), &Float32Array::from(&log_prob[..]));
    let _ = js_sys::Reflect::set(&o, &"ms".into(), &JsValue::from_f64(ms));
    o.into()
}

#[wasm_bindgen]
impl NinaPolicy {
    /// Loads a model (our safetensors format) and binds a backend: 'auto' | 'webgpu' | 'cpu'.
    /// Pipelines compile (and run once) here, not on the first sample.
    pub fn load(bytes: Vec<u8>, backend: String) -> Promise {
        future_to_promise(async move {
            let t0 = now_ms();
            let model = io::load_model_bytes("<model bytes>", bytes, None).map_err(js_err)?;
            let cpu = |reason: Option<String>| {
                let mut e = CpuExec::new(&model).with_threads(1);
                if let Some(r) = &reason {
                    e = e.with_fallback_reason(r.clone());
                }
                let info = e.info().clone();
                (Path::Cpu(e), info)
            };
            let (path, info) = match backend.as_str() {
                "cpu" => cpu(None),
                "webgpu" | "auto" => {
                    let gpu = webgpu().await;
                    let exec = match gpu {
                        Ok(g) => WgslExec::new(&model, g)
                            .await
                            .map_err(|e| format!("a kernel failed to compile: {e}")),
                        Err(e) => Err(e),
                    };
                    match (exec, backend.as_str()) {
                        (Ok(e), _) => {
                            let info = e.backend_info().clone();
                            (Path::Gpu(e), info)
                        }
                        (Err(reason), "auto") => cpu(Some(reason)),
                        (Err(reason), _) => {
                            return Err(js_err(format!("WebGPU unavailable: {reason}")))
                        }
                    }
                }
                other => {
                    return Err(js_err(format!(
                        "unknown backend `{other}` (auto, webgpu, cpu)"
                    )))
                }
            };
            let policy = NinaPolicy {
                inner: Rc::new(RefCell::new(Inner { model, path, info })),
                load_ms: now_ms() - t0,
            };
            Ok(policy.into())
        })
    }

    /// Median ms of `iters` bare submit-and-readback round trips (shaders/probe.wgsl: upload one
    /// chunk's worth of floats, one trivial dispatch, read it back) on the WebGPU device this policy
    /// runs on: the yardstick for a sample call's latency. Resolves to null on the CPU path.
    #[wasm_bindgen(js_name = bareRoundTripMs)]
    pub fn bare_round_trip_ms(&self, iters: u32) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(async move {
            let (on_gpu, n) = {
                let i = inner.borrow();
                (matches!(i.path, Path::Gpu(_)), i.model.config.flat_dim())
            };
            let gpu = GPU.with(|g| g.borrow().clone());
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
        let i = self.inner.borrow();
        to_js(&Info {
            path: i.info.path.as_str(),
            adapter: i.info.adapter.as_ref(),
            fallback_reason: i.info.fallback_reason.as_deref(),
            description: describe(&i.info),
        })
    }

    pub fn config(&self) -> JsValue {
        to_js(&self.inner.borrow().model.config)
    }

    #[wasm_bindgen(js_name = modelCard)]
    pub fn model_card(&self) -> JsValue {
        to_js(&self.inner.borrow().model.meta.model_card)
    }

    pub fn encoder(&self) -> JsValue {
        to_js(
            &self
                .inner
                .borrow()
                .model
                .encoder
                .as_ref()
                .map(|e| &e.config),
        )
    }

    #[wasm_bindgen(js_name = loadMs)]
    pub fn load_ms(&self) -> f64 {
        self.load_ms
    }

    /// n chunks for one observation, z ~ N(0, temperature^2) from ChaCha8(seed) (as native).
    pub fn sample(&self, obs: Vec<f32>, task: u32, n: u32, temperature: f32, seed: f64) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(async move {
            let t0 = now_ms();
            let mut i = inner.borrow_mut();
            let n = (n as usize).max(1);
            if !(seed >= 0.0 && seed.fract() == 0.0 && seed <= 9_007_199_254_740_991.0) {
                return Err(js_err("seed must be a non-negative integer"));
            }
            if !(temperature.is_finite() && temperature >= 0.0) {
                return Err(js_err(format!(
                    "temperature must be finite and non-negative, got {temperature}"
                )));
            }
            let h = i.embedding(&obs, task as usize).map_err(js_err)?;
            let mut z = vec![0.0; n * i.model.config.flat_dim()];
            nina_runtime::policy::seeded_noise(seed as u64, &mut z, temperature);
            let mut out = i.inverse(&h, &z, n).await.map_err(js_err)?;
            out.actions.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
            Ok(samples_result(out.actions, out.log_prob, now_ms() - t0))
        })
    }

    /// Chunks for caller-supplied base noise z (n * T * D values); clamp=false gives the raw inverse.
    #[wasm_bindgen(js_name = sampleWithNoise)]
    pub fn sample_with_noise(&self, obs: Vec<f32>, task: u32, z: Vec<f32>, clamp: bool) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(async move {
            let t0 = now_ms();
            let mut i = inner.borrow_mut();
            let f = i.model.config.flat_dim();
            if z.is_empty() || z.len() % f != 0 {
                return Err(js_err(format!(
                    "z: expected a multiple of {f} values, got {}",
                    z.len()
                )));
            }
            let h = i.embedding(&obs, task as usize).map_err(js_err)?;
            let mut out = i.inverse(&h, &z, z.len() / f).await.map_err(js_err)?;
            if clamp {
                out.actions.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
            }
            Ok(samples_result(out.actions, out.log_prob, now_ms() - t0))
        })
    }

    /// log p(actions | obs) for n chunks of one observation.
    #[wasm_bindgen(js_name = logProb)]
    pub fn log_prob(&self, obs: Vec<f32>, task: u32, actions: Vec<f32>) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(async move {
            let mut i = inner.borrow_mut();
            let f = i.model.config.flat_dim();
            if actions.is_empty() || actions.len() % f != 0 {
                return Err(js_err(format!(
                    "actions: expected a multiple of {f} values, got {}",
                    actions.len()
                )));
            }
            let h = i.embedding(&obs, task as usize).map_err(js_err)?;
            let out = i
                .forward(&h, &actions, actions.len() / f)
                .await
                .map_err(js_err)?;
            Ok(Float32Array::from(&out.log_prob[..]).into())
        })
    }
}
