//! Bytes as a model file's metadata JSON: the NinA config (then the model's shape and its parameter
//! count), the FLOWER config, the encoder description. Errors only, never a panic or a huge
//! allocation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use nina_runtime::baseline::FlowerConfig;
use nina_runtime::model::encoder::EncoderConfig;
use nina_runtime::{FlowConfig, NinaModel};

fuzz_target!(|data: &[u8]| {
    let Ok(s) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(c) = FlowConfig::from_json(s) {
        if let Ok(m) = NinaModel::skeleton(c) {
            let _ = m.param_counts();
        }
    }
    let _ = FlowerConfig::from_json(s);
    if let Ok(e) = serde_json::from_str::<EncoderConfig>(s) {
        if e.validate().is_ok() {
            let _ = nina_runtime::model::encoder::ObsEncoder::new(e, 16).map(|x| x.n_params());
        }
    }
});
