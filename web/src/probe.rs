//! `NinaProbe`: a bare submit-and-readback round trip on the page's WebGPU device, to measure what one
//! fused call costs beyond the GPU's own round trip.

use crate::js::{js_err, now_ms};
use js_sys::Promise;
use std::rc::Rc;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

/// The most floats a probe moves each way (64 MiB).
pub const MAX_PROBE_FLOATS: u32 = 1 << 24;

/// A bare submit-and-readback round trip on the page's WebGPU device (shaders/probe.wgsl): upload
/// `floats` values, one trivial dispatch (y = x + 1), read y back.
#[wasm_bindgen]
pub struct NinaProbe {
    pub(crate) probe: Rc<nina_runtime::exec::wgsl::Probe>,
    pub(crate) x: Rc<Vec<f32>>,
    pub(crate) setup_ms: f64,
}

#[wasm_bindgen]
impl NinaProbe {
    /// One round trip: resolves to `{ ms, maxAbsDiff }`, `maxAbsDiff` = max |y - (x + 1)| (0 when the
    /// kernel and the readback are right).
    pub fn run(&self) -> Promise {
        let (probe, x) = (self.probe.clone(), self.x.clone());
        future_to_promise(async move {
            let t0 = now_ms();
            let y = probe.run(&x).await.map_err(js_err)?;
            let ms = now_ms() - t0;
            if y.len() != x.len() {
                return Err(js_err(format!(
                    "the probe read back {} values, expected {}",
                    y.len(),
                    x.len()
                )));
            }
            let diff = x
                .iter()
                .zip(&y)
                .map(|(a, b)| (a + 1.0 - b).abs() as f64)
                .fold(0.0, f64::max);
            let obj = js_sys::Object::new();
            let _ = js_sys::Reflect::set(&obj, &"ms".into(), &JsValue::from_f64(ms));
            let _ = js_sys::Reflect::set(&obj, &"maxAbsDiff".into(), &JsValue::from_f64(diff));
            Ok(obj.into())
        })
    }

    /// Milliseconds spent compiling the probe's pipeline and creating its buffers.
    #[wasm_bindgen(js_name = setupMs)]
    pub fn setup_ms(&self) -> f64 {
        self.setup_ms
    }

    pub fn floats(&self) -> u32 {
        self.x.len() as u32
    }
}
