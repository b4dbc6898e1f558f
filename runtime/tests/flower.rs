//! The FLOWER baseline against its reference fixture (tests/fixtures/flower: the reference DiT run in
//! float64 on f32 weights): one velocity evaluation and the whole 4-step sampler, on burn-ndarray.

use nina_runtime::baseline::{FlowerConfig, FlowerRunner, FlowerWeights};
use nina_runtime::exec::burn::NdArray;
use nina_runtime::io::TensorFile;
use std::path::PathBuf;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/flower/flower-tiny")
}

fn worst(got: &[f32], want: &[f64]) -> f64 {
    got.iter()
        .zip(want)
        .map(|(&g, &w)| (g as f64 - w).abs() / w.abs().max(1.0))
        .fold(0.0, f64::max)
}

#[test]
fn flower_tiny_matches_the_reference_velocity_and_sampler() {
    let cfg = FlowerConfig::from_json(&std::fs::read_to_string(dir().join("config.json")).unwrap())
        .unwrap();
    let f = TensorFile::open(&dir().join("model.safetensors")).unwrap();
    let w = FlowerWeights::load(&f, cfg.clone()).unwrap();
    // The eef_delta path plus the unused action spaces and embedder give the reference's count.
    let unused_params: usize = w
        .unused
        .iter()
        .map(|n| f.shape(n).unwrap().iter().product::<usize>())
        .sum();
    assert_eq!(w.n_params() + unused_params, 651_423);
    let v = TensorFile::open(&dir().join("vectors.safetensors")).unwrap();
    let (b, s) = (3, cfg.context_len);
    let (t, a) = (cfg.act_window_size, cfg.action_dim);
    let features = v.f32("features", &[b, s, cfg.vlm_dim]).unwrap();
    let z = v.f32("z", &[b, t, a]).unwrap();
    let tt = v.f32("t", &[b]).unwrap();
    let runner = FlowerRunner::<NdArray>::new(&w, Default::default()).unwrap();
    let vel = runner.velocity(&features, b, s, &z, &tt).unwrap();
    let e_v = worst(&vel, &v.f64("v", &[b, t, a]).unwrap());
    let sample = runner.sample(&features, b, s, &z, 1).unwrap();
    let e_s = worst(&sample, &v.f64("sample", &[b, t, a]).unwrap());
    println!("flower-tiny burn-ndarray: worst rel err velocity {e_v:.2e}, 4-step sample {e_s:.2e}");
    // The reference itself rounds its time frequencies to f32 (tests/fixtures/flower/README.md).
    assert!(e_v < 1e-5, "velocity error {e_v}");
    assert!(e_s < 1e-5, "sample error {e_s}");
    // Samples for several noise rows of one observation match per-row calls (the cached context is
    // repeated correctly).
    let one = runner
        .sample(&features[..s * cfg.vlm_dim], 1, s, &z, 3)
        .unwrap();
    let each: Vec<f32> = (0..3)
        .flat_map(|r| {
            runner
                .sample(
                    &features[..s * cfg.vlm_dim],
                    1,
                    s,
                    &z[r * t * a..(r + 1) * t * a],
                    1,
                )
                .unwrap()
        })
        .collect();
    let d = one
        .iter()
        .zip(&each)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(d < 1e-5, "batched vs per-row sampling differ by {d}");
}

#[test]
fn flower_presets_have_the_spec_parameter_counts() {
    // Spec 8.5: only the eef_delta path of the 1024-wide, 18-block expert: 354 091 015 parameters,
    // of which the blocks are 18 x 18 884 096. The 31M preset by the same formula: 31.12M with all
    // three action spaces (ours holds one).
    let c = FlowerConfig::flower_330m();
    assert_eq!(c.mlp_hidden, 2816);
    let w = FlowerWeights::random(
        FlowerConfig {
            n_layers: 1,
            ..c.clone()
        },
        0,
    )
    .unwrap();
    let block: usize = w
        .tensors
        .iter()
        .filter(|(n, _)| n.starts_with("dit.0.") && !n.ends_with(".cos") && !n.ends_with(".sin"))
        .map(|(_, (_, v))| v.len())
        .sum();
    assert_eq!(block, 18_884_096);
    let rest = w.n_params() - block;
    assert_eq!(
        rest + 18 * block,
        354_091_015,
        "eef_delta path of flower-330m"
    );
    let bad = FlowerConfig { n_heads: 7, ..c };
    assert!(bad.validate().unwrap_err().to_string().contains("n_heads"));
}
