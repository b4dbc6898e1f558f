//! A short, fixed-seed fuzzing pass over the model loader on stable Rust (the coverage-guided run is
//! `fuzz/`, cargo-fuzz on nightly: see fuzz/README.md). Real model files and their metadata are
//! mutated the ways hostile files differ from good ones (bit flips, truncation, absurd numbers in the
//! header and the metadata JSON, NaN in the weights); every input must load cleanly or fail with an
//! error, never panic, and whatever loads must sample without panicking and never return a
//! non-finite value as a success.

use nina_runtime::io::{self, TensorFile};
use nina_runtime::policy::{Noise, Observation, Request};
use nina_runtime::{FlowConfig, Policy, PolicyKind};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// What the fuzz target does with one input (the same code as fuzz/fuzz_targets/model_file.rs).
fn exercise(bytes: Vec<u8>) {
    let Ok(f) = TensorFile::from_bytes("fuzz", bytes) else {
        return;
    };
    let Ok(kind) = io::policy_kind(&f) else {
        return;
    };
    match kind {
        PolicyKind::Nina => {
            let Ok(m) = nina_runtime::NinaModel::from_file(&f, None) else {
                return;
            };
            let _ = m.param_counts();
            let _ = m.tensors();
            let enc = m.encoder.as_ref().map(|e| e.config.state_dim);
            let v = m.config.vlm_dim;
            let mut p = Policy::on(
                m,
                "cpu"
                    .parse::<nina_runtime::policy::BackendChoice>()
                    .unwrap(),
            )
            .expect("the CPU path opens");
            let values = vec![0.25f32; enc.unwrap_or(v)];
            let req = Request::sample(Vec::new(), 1, 2)
                .with_obs(Observation::Either {
                    values: values.into(),
                    tasks: vec![0].into(),
                })
                .with_noise(Noise::Seed(1));
            if let Ok(o) = p.run(req) {
                assert!(o.values.iter().all(|x| x.is_finite()));
                assert!(o.log_prob.iter().flatten().all(|x| x.is_finite()));
            }
        }
        #[cfg(feature = "burn")]
        _ => {
            let _ = nina_runtime::baseline::BaselineFile::from_file(&f);
        }
        #[cfg(not(feature = "burn"))]
        _ => {}
    }
}

/// One mutation of `base`, chosen by `rng`.
fn mutate(base: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut b = base.to_vec();
    let header = 8 + u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let header = header.min(b.len());
    match rng.random_range(0..8u32) {
        // Flip bits in the header (names, dtypes, shapes, offsets, metadata).
        0 | 1 => {
            for _ in 0..rng.random_range(1..6) {
                let i = rng.random_range(8..header.max(9));
                b[i] ^= 1 << rng.random_range(0..8);
            }
        }
        // Truncate anywhere.
        2 => b.truncate(rng.random_range(0..b.len())),
        // A header length that lies.
        3 => {
            let v: u64 = match rng.random_range(0..4u32) {
                0 => 0,
                1 => u64::MAX,
                2 => header as u64 + rng.random_range(1..64),
                _ => rng.random_range(0..header as u64),
            };
            b[..8].copy_from_slice(&v.to_le_bytes());
        }
        // Absurd numbers spliced over digits of the header (sizes, offsets, config fields).
        4 | 5 => {
            let text = String::from_utf8_lossy(&b[8..header]).into_owned();
            let digits: Vec<usize> = text
                .char_indices()
                .filter(|(_, c)| c.is_ascii_digit())
                .map(|(i, _)| i)
                .collect();
            if !digits.is_empty() {
                let at = digits[rng.random_range(0..digits.len())];
                let with = [
                    "1000000000000",
                    "18446744073709551615",
                    "4611686018427387904",
                    "0",
                    "-1",
                    "1e308",
                    "NaN",
                ][rng.random_range(0..7)];
                let mut t = text.clone();
                t.replace_range(at..at + 1, with);
                let mut out = (t.len() as u64).to_le_bytes().to_vec();
                out.extend_from_slice(t.as_bytes());
                out.extend_from_slice(&b[header..]);
                b = out;
            }
        }
        // NaN, infinity or huge values in the weights.
        6 => {
            for _ in 0..rng.random_range(1..4) {
                if b.len() > header + 4 {
                    let i = rng.random_range(header..b.len() - 4) & !3;
                    let v = [f32::NAN, f32::INFINITY, 3e38, -3e38][rng.random_range(0..4)];
                    b[i..i + 4].copy_from_slice(&v.to_le_bytes());
                }
            }
        }
        // Random bytes anywhere.
        _ => {
            for _ in 0..rng.random_range(1..16) {
                let i = rng.random_range(0..b.len());
                b[i] = rng.random();
            }
        }
    }
    b
}

#[test]
fn mutated_model_files_never_panic() {
    let files = [
        "tests/fixtures/nina/mlp-t6d4/model.safetensors",
        "tests/fixtures/nina/trans-t4d3/model.safetensors",
        "models/mt10-mse.safetensors",
        "models/lasa-mlp.safetensors",
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(20261217);
    let mut n = 0;
    for file in files {
        let base = std::fs::read(root().join(file)).unwrap();
        let per = if base.len() > 500_000 { 150 } else { 700 };
        for _ in 0..per {
            exercise(mutate(&base, &mut rng));
            n += 1;
        }
    }
    // A reference state_dict with its config too (the config mutated separately below).
    eprintln!("{n} mutated model files loaded or refused without a panic");
    assert!(n >= 2000);
}

#[test]
fn mutated_metadata_json_never_panics() {
    let text = std::fs::read_to_string(root().join("tests/fixtures/nina/trans-small/config.json"))
        .unwrap();
    let flower =
        serde_json::to_string(&nina_runtime::baseline::FlowerConfig::flower_31m()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut n = 0;
    for base in [text, flower] {
        for _ in 0..1500 {
            let mut t: Vec<char> = base.chars().collect();
            for _ in 0..rng.random_range(1..5) {
                let i = rng.random_range(0..t.len());
                match rng.random_range(0..3u32) {
                    0 => {
                        t[i] = ['9', '0', '-', '.', 'e', '"', '{', '}', ','][rng.random_range(0..9)]
                    }
                    1 => {
                        let s = ["1000000000000", "4294967297", "-3", "1e400", "null", "true"]
                            [rng.random_range(0..6)];
                        t.splice(i..i, s.chars());
                    }
                    _ => {
                        t.remove(i);
                    }
                }
            }
            let s: String = t.into_iter().collect();
            let _ = FlowConfig::from_json(&s)
                .map(|c| nina_runtime::NinaModel::skeleton(c).map(|m| m.param_counts()));
            let _ = nina_runtime::baseline::FlowerConfig::from_json(&s);
            let _ = serde_json::from_str::<nina_runtime::model::encoder::EncoderConfig>(&s)
                .map(|e| e.validate());
            n += 1;
        }
    }
    eprintln!("{n} mutated metadata JSON texts parsed or refused without a panic");
}
