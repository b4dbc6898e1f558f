//! Bytes as one WebSocket frame to `nina serve`: the server's own parser (native/src/serve/protocol.rs,
//! compiled in here) and the policy layer's checks behind it. Errors only, never a panic.
#![no_main]

#[path = "../../native/src/serve/protocol.rs"]
#[allow(dead_code)]
mod protocol;

use libfuzzer_sys::fuzz_target;
use nina_runtime::{FlowConfig, PolicyKind, Rules};
use rand::SeedableRng;

fuzz_target!(|data: &[u8]| {
    let shape = FlowConfig {
        n_layers: 2,
        affine_dim: 8,
        act_window_size: 10,
        action_dim: 2,
        vlm_dim: 16,
        cond_dim: 8,
        ..FlowConfig::nina_mlp()
    };
    let rules = Rules::new(shape, None, PolicyKind::Nina);
    let p = protocol::parse(data, rules.limits.max_obs, protocol::Floats::Bin);
    if let Ok(protocol::Frame::Work(req)) = p.frame {
        let _ = rules.prepare(req, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
    }
});
