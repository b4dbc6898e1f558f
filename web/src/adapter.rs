//! The browser's WebGPU adapter and device: what the browser says about its adapter (read before any
//! device is opened, and what `auto` decides on), the page's one device, and a backend described in
//! words.

use crate::js::{get, get_str, to_js};
use js_sys::Promise;
use nina_runtime::exec::wgsl::gpu::Gpu;
use nina_runtime::policy::{BackendInfo, PathKind};
use nina_runtime::NinaError;
use serde::Serialize;
use std::cell::RefCell;
use std::sync::Arc;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::{future_to_promise, JsFuture};

thread_local! {
    /// One WebGPU device per page: a second request would fail or waste memory, and switching
    /// backends back and forth must not leak devices.
    static GPU: RefCell<Option<Arc<Gpu>>> = const { RefCell::new(None) };
}

/// What the browser says about its WebGPU adapter (`GPUAdapter.info`, `isFallbackAdapter`): wgpu's
/// own adapter info is mostly empty in a browser.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BrowserAdapter {
    vendor: String,
    architecture: String,
    device: String,
    description: String,
    is_fallback_adapter: bool,
    /// Any sign of a software rasteriser, in words (`None`: none seen).
    pub software: Option<String>,
}

impl BrowserAdapter {
    /// A software rasteriser in words, when there is any sign of one.
    pub fn software(&self) -> Option<String> {
        let text = format!(
            "{} {} {} {}",
            self.vendor, self.architecture, self.device, self.description
        )
        .to_lowercase();
        let known = [
            "swiftshader",
            "llvmpipe",
            "lavapipe",
            "software",
            "basic render",
        ];
        if self.is_fallback_adapter {
            Some(format!(
                "the browser reports a fallback adapter{}",
                self.named()
            ))
        } else if known.iter().any(|k| text.contains(k)) {
            Some(format!("a software rasteriser{}", self.named()))
        } else {
            None
        }
    }

    fn named(&self) -> String {
        let name = [
            &self.description,
            &self.device,
            &self.architecture,
            &self.vendor,
        ]
        .into_iter()
        .find(|s| !s.is_empty());
        name.map(|n| format!(" ({n})")).unwrap_or_default()
    }
}

/// Asks `navigator.gpu` for an adapter and reads what it says about itself; `Err` says why there is
/// none.
pub async fn browser_adapter() -> Result<BrowserAdapter, String> {
    let window = web_sys::window().ok_or("no window")?;
    let gpu = get(&window.navigator(), "gpu");
    if gpu.is_undefined() || gpu.is_null() {
        return Err("navigator.gpu is not available".into());
    }
    let request = get(&gpu, "requestAdapter")
        .dyn_into::<js_sys::Function>()
        .map_err(|_| "navigator.gpu.requestAdapter is not a function")?;
    let promise = request
        .call0(&gpu)
        .map_err(|e| format!("requestAdapter() threw: {e:?}"))?;
    let adapter = JsFuture::from(Promise::from(promise))
        .await
        .map_err(|e| format!("requestAdapter() failed: {e:?}"))?;
    if adapter.is_null() || adapter.is_undefined() {
        return Err("no WebGPU adapter (requestAdapter() offered none)".into());
    }
    let info = get(&adapter, "info");
    let fallback = get(&info, "isFallbackAdapter")
        .as_bool()
        .or_else(|| get(&adapter, "isFallbackAdapter").as_bool())
        .unwrap_or(false);
    let mut a = BrowserAdapter {
        vendor: get_str(&info, "vendor"),
        architecture: get_str(&info, "architecture"),
        device: get_str(&info, "device"),
        description: get_str(&info, "description"),
        is_fallback_adapter: fallback,
        software: None,
    };
    a.software = a.software();
    Ok(a)
}

/// `webgpuAdapter()`'s answer: the adapter the browser offers, or why there is none.
#[derive(Serialize)]
struct AdapterReport<'a> {
    available: bool,
    reason: Option<&'a str>,
    #[serde(flatten)]
    adapter: Option<&'a BrowserAdapter>,
}

/// What the browser says about its WebGPU adapter, without opening a device: `{ available: true,
/// vendor, architecture, device, description, is_fallback_adapter, software }` (`software`: a sign
/// of a software rasteriser in words, or null), or `{ available: false, reason }`. The same reading
/// `auto` decides on.
#[wasm_bindgen(js_name = webgpuAdapter)]
pub fn webgpu_adapter() -> Promise {
    future_to_promise(async move {
        let b = browser_adapter().await;
        Ok(to_js(&AdapterReport {
            available: b.is_ok(),
            reason: b.as_ref().err().map(String::as_str),
            adapter: b.as_ref().ok(),
        }))
    })
}

/// The page's WebGPU device if it was opened.
pub fn opened() -> Option<Arc<Gpu>> {
    GPU.with(|g| g.borrow().clone())
}

/// The page's WebGPU device (opened once). An `Arc` because the runtime's GPU paths share a device
/// that way natively; the browser has one thread.
#[allow(clippy::arc_with_non_send_sync)]
pub async fn webgpu() -> Result<Arc<Gpu>, String> {
    if let Some(g) = GPU.with(|g| g.borrow().clone()) {
        return Ok(g);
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

pub fn describe(info: &BackendInfo, browser: Option<&BrowserAdapter>) -> String {
    let named = browser.map(|b| b.named()).unwrap_or_default();
    match (&info.adapter, info.path) {
        (Some(a), PathKind::Wgsl) if !a.name.is_empty() => {
            format!(
                "WebGPU: fused WGSL kernels on {} ({})",
                a.name, a.device_type
            )
        }
        (Some(_), PathKind::Wgsl) if !named.is_empty() => {
            format!("WebGPU: fused WGSL kernels on the browser's adapter{named}")
        }
        (Some(_), PathKind::Wgsl) => {
            "WebGPU: fused WGSL kernels on the browser's adapter (its name is not exposed)".into()
        }
        _ => match &info.fallback_reason {
            Some(r) => format!("CPU path in wasm (WebGPU not used: {r})"),
            None => "CPU path in wasm (chosen)".to_string(),
        },
    }
}
