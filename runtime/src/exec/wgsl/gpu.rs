//! A wgpu adapter, device and queue, and how we choose them. On native the same device is shared
//! with burn-wgpu (one per adapter per process), so the burn path and the fused kernels run on one
//! adapter with one set of buffers; in the browser the page requests it asynchronously.

use crate::error::{NinaError, Result};
use crate::exec::AdapterInfo;
use std::sync::Arc;

/// One opened adapter.
pub struct Gpu {
    /// The wgpu instance the adapter was enumerated from.
    pub instance: wgpu::Instance,
    /// The chosen adapter.
    pub adapter: wgpu::Adapter,
    /// The device opened on it, with the adapter's own limits and features.
    pub device: wgpu::Device,
    /// The device's queue, which every submission goes through.
    pub queue: wgpu::Queue,
    /// The adapter as reported in results and messages.
    pub info: AdapterInfo,
    #[cfg(all(feature = "burn", not(target_arch = "wasm32")))]
    burn_device: std::sync::OnceLock<burn::backend::wgpu::WgpuDevice>,
}

/// The adapter's name, backend, device type and driver (name and info joined) as an [`AdapterInfo`].
pub fn adapter_info(a: &wgpu::Adapter) -> AdapterInfo {
    let i = a.get_info();
    let driver = match (i.driver.is_empty(), i.driver_info.is_empty()) {
        (false, false) => format!("{} {}", i.driver, i.driver_info),
        (false, true) => i.driver.clone(),
        (true, false) => i.driver_info.clone(),
        (true, true) => String::new(),
    };
    AdapterInfo {
        name: i.name.clone(),
        backend: format!("{:?}", i.backend),
        device_type: format!("{:?}", i.device_type),
        driver,
    }
}

/// Software rasterisers (lavapipe/llvmpipe, SwiftShader, WARP) report device type `Cpu`.
pub fn is_software(a: &wgpu::Adapter) -> bool {
    a.get_info().device_type == wgpu::DeviceType::Cpu
}

/// Does `filter` (case-insensitive substring of "name backend device_type", or an index "#N") select
/// adapter number `index`?
pub fn matches(a: &wgpu::Adapter, index: usize, filter: &str) -> bool {
    if let Some(n) = filter.strip_prefix('#') {
        return n.parse::<usize>().ok() == Some(index);
    }
    let i = adapter_info(a);
    format!("{} {} {}", i.name, i.backend, i.device_type)
        .to_lowercase()
        .contains(&filter.to_lowercase())
}

impl Gpu {
    /// Opens a device on `adapter` with the adapter's own limits and features (as burn-wgpu does).
    pub async fn open(instance: wgpu::Instance, adapter: wgpu::Adapter) -> Result<Self> {
        let info = adapter_info(&adapter);
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("nina"),
                required_features: adapter
                    .features()
                    .difference(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS),
                required_limits: adapter.limits(),
                memory_hints: wgpu::MemoryHints::MemoryUsage,
                ..Default::default()
            })
            .await
            .map_err(|e| {
                NinaError::backend("wgpu", format!("device request on {info} failed: {e}"))
            })?;
        // Errors are captured per operation with error scopes; never let wgpu's default handler panic.
        device.on_uncaptured_error(Arc::new(|e| eprintln!("nina: uncaptured wgpu error: {e}")));
        Ok(Gpu {
            instance,
            adapter,
            device,
            queue,
            info,
            #[cfg(all(feature = "burn", not(target_arch = "wasm32")))]
            burn_device: std::sync::OnceLock::new(),
        })
    }

    /// Browser (or any async host): the best adapter `navigator.gpu` offers.
    pub async fn request_default() -> Result<Self> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::all(),
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapter = instance
            .request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                ..Default::default()
            })
            .await
            .map_err(|e| NinaError::backend("wgpu", format!("no adapter: {e}")))?;
        Self::open(instance, adapter).await
    }

    /// burn-wgpu's device on this same wgpu device (registered once per process).
    #[cfg(all(feature = "burn", not(target_arch = "wasm32")))]
    pub fn burn_device(&self) -> burn::backend::wgpu::WgpuDevice {
        self.burn_device
            .get_or_init(|| {
                let setup = burn::backend::wgpu::WgpuSetup {
                    instance: self.instance.clone(),
                    adapter: self.adapter.clone(),
                    device: self.device.clone(),
                    queue: self.queue.clone(),
                    backend: self.adapter.get_info().backend,
                };
                burn::backend::wgpu::init_device(setup, Default::default())
            })
            .clone()
    }
}

#[cfg(not(target_arch = "wasm32"))]
mod native {
    use super::*;

    fn rank(a: &wgpu::Adapter) -> u32 {
        let i = a.get_info();
        let ty = match i.device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Other => 3,
            wgpu::DeviceType::Cpu => 4,
        };
        // Prefer the native APIs over GL for the same device.
        let api = match i.backend {
            wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
            wgpu::Backend::BrowserWebGpu => 0,
            _ => 1,
        };
        ty * 2 + api
    }

    use std::sync::{Mutex, OnceLock};

    fn instance() -> wgpu::Instance {
        wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::all(),
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        })
    }

    /// Every adapter wgpu can see on this machine, in enumeration order.
    pub fn enumerate() -> (wgpu::Instance, Vec<wgpu::Adapter>) {
        let inst = instance();
        let adapters = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
        (inst, adapters)
    }

    static OPENED: OnceLock<Mutex<Vec<(String, Arc<Gpu>)>>> = OnceLock::new();

    /// Opens (once per process) the adapter chosen by `filter` or, without one, the best adapter,
    /// hardware before software. `allow_software = false` rejects software rasterisers with a reason
    /// (that is what `--backend auto` uses: the CPU path beats a CPU rasteriser).
    pub fn shared(filter: Option<&str>, allow_software: bool) -> Result<Arc<Gpu>> {
        let (inst, adapters) = enumerate();
        if adapters.is_empty() {
            return Err(NinaError::backend(
                "wgpu",
                "no wgpu adapter found (no Vulkan, Metal, DX12 or GL driver reachable)",
            ));
        }
        let mut candidates: Vec<(usize, &wgpu::Adapter)> = adapters
            .iter()
            .enumerate()
            .filter(|(i, a)| filter.is_none_or(|f| matches(a, *i, f)))
            .collect();
        if candidates.is_empty() {
            let names: Vec<String> = adapters
                .iter()
                .map(|a| adapter_info(a).to_string())
                .collect();
            return Err(NinaError::backend(
                "wgpu",
                format!(
                    "no adapter matches `{}`; found: {}",
                    filter.unwrap_or(""),
                    names.join("; ")
                ),
            ));
        }
        candidates.sort_by_key(|(_, a)| rank(a));
        let (_, best) = candidates[0];
        if !allow_software && is_software(best) {
            return Err(NinaError::backend(
                "wgpu",
                format!(
                    "only a software adapter was found ({}); the CPU path is faster than a CPU rasteriser",
                    adapter_info(best)
                ),
            ));
        }
        let key = format!("{:?}", best.get_info());
        let opened = OPENED.get_or_init(|| Mutex::new(Vec::new()));
        let mut list = opened.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, g)) = list.iter().find(|(k, _)| *k == key) {
            return Ok(g.clone());
        }
        let gpu = Arc::new(pollster::block_on(Gpu::open(inst, best.clone()))?);
        list.push((key, gpu.clone()));
        Ok(gpu)
    }
}

#[cfg(not(target_arch = "wasm32"))]
pub use native::{enumerate, shared};

/// Mesa's device-select Vulkan layer (an implicit layer installed with mesa-vulkan-drivers) prints
/// `error: XDG_RUNTIME_DIR is invalid or not set in the environment.` twice for every wgpu instance on
/// a machine without a desktop session, though nothing is wrong: a newcomer reads it as a failure. The
/// layer only reorders GPUs, which nina ranks itself, so when XDG_RUNTIME_DIR is not a valid path
/// (exactly when it would print) and the user has not set NODEVICE_SELECT, this turns the layer off.
/// Front ends call it first thing, before any other thread exists (it sets an environment variable).
#[cfg(not(target_arch = "wasm32"))]
pub fn quiet_headless_vulkan() {
    let dir_ok =
        std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_absolute());
    if !dir_ok && std::env::var_os("NODEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}
