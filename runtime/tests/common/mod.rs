//! Shared helpers for the runtime's integration tests: the reference fixtures (copied from the
//! reference run into tests/fixtures/nina) and the tolerance checks of the core issue.
#![allow(dead_code)]

use nina_runtime::io::TensorFile;
use nina_runtime::NinaModel;
use std::path::PathBuf;

/// The reference fixtures: `NINA_FIXTURES` when set (a test binary carried to another machine, e.g.
/// by tools/gpu-pack.sh), else the checkout's tests/fixtures/nina.
pub fn fixtures_dir() -> PathBuf {
    match std::env::var_os("NINA_FIXTURES") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/nina"),
    }
}

/// Every fixture case directory, sorted.
pub fn cases() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(fixtures_dir())
        .expect("tests/fixtures/nina exists")
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("model.safetensors").exists())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    assert!(v.len() >= 6, "expected the reference fixtures, found {v:?}");
    v
}

pub struct Case {
    pub name: String,
    pub model: NinaModel,
    pub batch: usize,
    pub h: Vec<f32>,
    pub z: Vec<f32>,
    pub actions: Vec<f32>,
    pub sample: Vec<f64>,
    pub latent: Vec<f64>,
    pub log_prob: Vec<f64>,
}

pub fn load_case(name: &str) -> Case {
    let dir = fixtures_dir().join(name);
    let model = nina_runtime::NinaModel::open(&dir.join("model.safetensors"), None)
        .expect("fixture model loads");
    let v = TensorFile::open(&dir.join("vectors.safetensors")).unwrap();
    let cfg = &model.config;
    let b = v.shape("h").unwrap()[0];
    let chunk = [b, cfg.act_window_size, cfg.action_dim];
    Case {
        name: name.to_string(),
        batch: b,
        h: v.f32("h", &[b, cfg.vlm_dim]).unwrap(),
        z: v.f32("z", &chunk).unwrap(),
        actions: v.f32("actions", &chunk).unwrap(),
        sample: v.f64("sample", &chunk).unwrap(),
        latent: v.f64("latent", &chunk).unwrap(),
        log_prob: v.f64("log_prob", &[b]).unwrap(),
        model,
    }
}

/// The worst value of |got - want| / max(1, |want|).
pub fn worst_rel(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    got.iter()
        .zip(want)
        .map(|(&g, &w)| (g as f64 - w).abs() / w.abs().max(1.0))
        .fold(0.0, f64::max)
}

/// Tolerances of the core issue: chunks 1e-4, log-likelihoods 1e-3, relative to max(1, |expected|).
pub const TOL_CHUNK: f64 = 1e-4;
pub const TOL_LOGP: f64 = 1e-3;

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The shared adapter, or None (with a message) when this machine has none and none is required
/// (NINA_REQUIRE_ADAPTER=1, set by tests/run.sh where lavapipe is installed, makes it a failure).
pub fn gpu_or_skip(test: &str) -> Option<std::sync::Arc<nina_runtime::exec::wgsl::gpu::Gpu>> {
    match nina_runtime::exec::wgsl::gpu::shared(None, true) {
        Ok(g) => {
            println!("{test}: running on {}", g.info);
            Some(g)
        }
        Err(e) => {
            if std::env::var("NINA_REQUIRE_ADAPTER").is_ok_and(|v| v == "1") {
                panic!("{test}: NINA_REQUIRE_ADAPTER=1 but no adapter: {e}");
            }
            println!("{test}: no wgpu adapter ({e}); GPU paths not run, CPU path only");
            None
        }
    }
}
