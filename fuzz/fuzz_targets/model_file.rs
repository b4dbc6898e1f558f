//! Bytes as a model file: parse, detect the kind, build the model, count and save it, and sample from
//! it on the CPU path. Everything must be an error or a finite result, never a panic or an abort.
#![no_main]

use libfuzzer_sys::fuzz_target;
use nina_runtime::io::{self, TensorFile};
use nina_runtime::policy::{Noise, Observation, Request};
use nina_runtime::{Policy, PolicyKind};

fuzz_target!(|data: &[u8]| {
    let Ok(f) = TensorFile::from_bytes("fuzz", data.to_vec()) else {
        return;
    };
    if io::policy_kind(&f).ok() != Some(PolicyKind::Nina) {
        return;
    }
    let Ok(m) = nina_runtime::NinaModel::from_file(&f, None) else {
        return;
    };
    let _ = m.param_counts();
    let _ = m.tensors();
    let width = m.encoder.as_ref().map_or(m.config.vlm_dim, |e| e.config.state_dim);
    let Ok(mut p) = Policy::on(m, "cpu".parse::<nina_runtime::policy::BackendChoice>().unwrap()) else {
        return;
    };
    let req = Request::sample(Vec::new(), 1, 2)
        .with_obs(Observation::Either {
            values: vec![0.25f32; width].into(),
            tasks: vec![0].into(),
        })
        .with_noise(Noise::Seed(1));
    if let Ok(o) = p.run(req) {
        assert!(o.values.iter().all(|x| x.is_finite()), "a non-finite success");
    }
});
