//! Invertibility (per layer and for the whole flow), our file format's round trip, the paper-size
//! models, and bad input: every failure is a typed error naming the tensor or field.

mod common;

use common::*;
use nina_runtime::exec::burn::{BurnExec, NdArray};
use nina_runtime::exec::cpu::CpuExec;
use nina_runtime::flow::convert::{tensor2, to_vec};
use nina_runtime::flow::NinaHead;
use nina_runtime::io::{self, TensorFile};
use nina_runtime::policy::{BackendChoice, Noise, PathKind};
use nina_runtime::{Executor, FlowConfig, NinaError, NinaModel, Policy, Request};
use std::sync::Arc;

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("nina-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn every_layer_inverts_and_log_dets_cancel() {
    let dev = Default::default();
    for name in cases() {
        let case = load_case(&name);
        let head = NinaHead::<NdArray>::new(&case.model, &dev);
        let f = case.model.config.flat_dim();
        let b = case.batch;
        let c = head.condition(tensor2(&case.h, b, case.model.config.vlm_dim, &dev));
        let mut worst = 0.0f32;
        let mut x = tensor2::<NdArray>(&case.actions, b, f, &dev);
        for st in &head.nf.steps {
            let p = st.perm.forward(x.clone());
            worst = worst.max(max_abs_diff(
                &to_vec(st.perm.inverse(p.clone())),
                &to_vec(x.clone()),
            ));
            let (y, ld_f) = st.coupling.forward(p.clone(), c.clone());
            let (back, ld_i) = st.coupling.inverse(y.clone(), c.clone());
            worst = worst.max(max_abs_diff(&to_vec(back), &to_vec(p)));
            // The inverse reports the forward log-det at the point it returns: they must agree.
            worst = worst.max(max_abs_diff(&to_vec(ld_f), &to_vec(ld_i)));
            x = y;
            if let Some(plu) = &st.plu {
                let (z, _) = plu.forward(x.clone());
                let back = z.clone().matmul(plu.inverse_matrix());
                worst = worst.max(max_abs_diff(&to_vec(back), &to_vec(x.clone())));
                // log|det W| computed from the matrix itself equals sum log|s|.
                let w = plu.to_model().weight_f64();
                let det = lu_log_abs_det(&w, f);
                let ld: f32 = to_vec(plu.log_det())[0];
                assert!(
                    (det - ld as f64).abs() < 1e-3,
                    "{name}: PLU log-det {ld} vs {det}"
                );
                x = z;
            }
        }
        println!("{name:<12} per-layer round trip worst abs error {worst:.2e}");
        assert!(worst < 1e-4, "{name}: per-layer round trip error {worst}");
    }
}

/// log|det A| by partial-pivot elimination, independent of the PLU parametrisation.
fn lu_log_abs_det(a: &[f64], n: usize) -> f64 {
    let mut m = a.to_vec();
    let mut ld = 0.0;
    for k in 0..n {
        let p = (k..n)
            .max_by(|&i, &j| m[i * n + k].abs().total_cmp(&m[j * n + k].abs()))
            .unwrap();
        for j in 0..n {
            m.swap(k * n + j, p * n + j);
        }
        let d = m[k * n + k];
        ld += d.abs().ln();
        for i in k + 1..n {
            let f = m[i * n + k] / d;
            for j in k..n {
                m[i * n + j] -= f * m[k * n + j];
            }
        }
    }
    ld
}

#[test]
fn whole_flow_round_trips_on_both_paths() {
    for name in cases() {
        let case = load_case(&name);
        let paths: Vec<(&str, Box<dyn Executor>)> = vec![
            ("cpu", Box::new(CpuExec::new(&case.model))),
            ("burn-ndarray", Box::new(BurnExec::ndarray(&case.model))),
        ];
        for (path, mut exec) in paths {
            let inv = exec.inverse(&case.h, case.batch, &case.z, 1).unwrap();
            let fwd = exec.forward(&case.h, case.batch, &inv.actions, 1).unwrap();
            let err_z = worst_rel(
                &fwd.latent,
                &case.z.iter().map(|&v| v as f64).collect::<Vec<_>>(),
            );
            let lp_f: Vec<f64> = fwd.log_prob.iter().map(|&v| v as f64).collect();
            let err_lp = worst_rel(&inv.log_prob, &lp_f);
            println!("{name:<12} {path:<13} z->x->z worst rel {err_z:.2e}, log p inverse vs forward {err_lp:.2e}");
            // Random 28-layer flows amplify f32 rounding both ways (spec 1.7: ~8e-4 for mlp-paper).
            assert!(err_z < 2e-3, "{name} {path}: round trip {err_z}");
            assert!(err_lp < 1e-3, "{name} {path}: log p {err_lp}");
        }
    }
}

#[test]
fn our_format_round_trips_bit_for_bit() {
    for name in cases() {
        let case = load_case(&name);
        let path = tmp(&format!("{name}.safetensors"));
        let mut m = case.model.clone();
        m.meta.model_card = Some(serde_json::json!({"name": name, "data": "fixture"}));
        m.meta.action_stats = Some(serde_json::json!({"low": [-1.0], "high": [1.0]}));
        m.save(&path).unwrap();
        // The same model gives the same bytes every time (the header's keys in one order, not a hash
        // map's), and a saved file loaded and saved again is the same file.
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(m.to_bytes().unwrap(), bytes, "{name}: two saves differ");
        let again = nina_runtime::NinaModel::from_bytes("again", bytes.clone(), None).unwrap();
        assert_eq!(
            again.to_bytes().unwrap(),
            bytes,
            "{name}: load and save changed the file"
        );
        // Our format needs no config.json: the config is in the metadata.
        let loaded = nina_runtime::NinaModel::open(&path, None).unwrap();
        assert_eq!(loaded.config, m.config);
        assert_eq!(loaded.steps, m.steps);
        assert_eq!(loaded.cond_proj, m.cond_proj);
        assert_eq!(loaded.meta.model_card, m.meta.model_card);
        assert_eq!(loaded.meta.format.as_str(), "nina/1");
        assert!(
            loaded.meta.unused_tensors.is_empty(),
            "{:?}",
            loaded.meta.unused_tensors
        );
        let a = CpuExec::new(&case.model)
            .inverse(&case.h, case.batch, &case.z, 1)
            .unwrap();
        let b = CpuExec::new(&loaded)
            .inverse(&case.h, case.batch, &case.z, 1)
            .unwrap();
        assert_eq!(a, b, "{name}: outputs differ after save/load");
        // Every tensor the reference stored is kept, under the same name.
        let orig = TensorFile::open(&fixtures_dir().join(&name).join("model.safetensors")).unwrap();
        let ours = TensorFile::open(&path).unwrap();
        assert_eq!(orig.names(), ours.names(), "{name}: tensor names differ");
        std::fs::remove_file(&path).ok();
    }
}

#[test]
fn paper_sizes_have_the_reference_parameter_counts_and_load() {
    let mlp = NinaModel::random(FlowConfig::nina_mlp(), 1).unwrap();
    assert_eq!(mlp.param_counts(), (2_234_384, 1_959_984));
    let tr = NinaModel::random(FlowConfig::nina_transformer(), 2).unwrap();
    assert_eq!(tr.param_counts(), (38_743_304, 38_566_904));
    assert_eq!(
        tr.tensors().len() - 2,
        1134,
        "flow state_dict keys (spec section 5)"
    );
    // The paper's NinA-Transformer file (about 154 MB) loads and runs.
    let path = tmp("nina-transformer.safetensors");
    tr.save(&path).unwrap();
    let size = std::fs::metadata(&path).unwrap().len();
    assert!(size > 150_000_000, "file is {size} bytes");
    let loaded = nina_runtime::NinaModel::open(&path, None).unwrap();
    assert_eq!(loaded.steps, tr.steps);
    let h: Vec<f32> = (0..1024).map(|i| ((i % 17) as f32 - 8.0) / 8.0).collect();
    let z: Vec<f32> = (0..70).map(|i| ((i % 7) as f32 - 3.0) / 2.0).collect();
    let mut p = Policy::new(Arc::new(loaded), Box::new(CpuExec::new(&tr)));
    let given = || Request::sample(&h[..], 1, 1).with_noise(Noise::Given(z[..].into()));
    let s = p.run(given()).unwrap();
    let lp = s.log_prob.as_ref().expect("a NinA policy gives log p");
    assert!(s.values.iter().all(|v| v.is_finite()) && lp[0].is_finite());
    let x = p.run(given().with_clamp(false)).unwrap().values;
    let back = p.run(Request::latent(&h[..], 1, &x[..])).unwrap().values;
    assert!(max_abs_diff(&back, &z) < 1e-3);
    std::fs::remove_file(&path).ok();
}

fn fixture_bytes(name: &str) -> Vec<u8> {
    std::fs::read(fixtures_dir().join(name).join("model.safetensors")).unwrap()
}

fn cfg_of(name: &str) -> FlowConfig {
    nina_runtime::model::file::read_config(&fixtures_dir().join(name).join("config.json")).unwrap()
}

#[test]
fn bad_files_give_typed_errors_naming_the_problem() {
    let bytes = fixture_bytes("mlp-small");
    let cfg = cfg_of("mlp-small");
    // Truncated.
    let err = nina_runtime::NinaModel::from_bytes(
        "truncated.safetensors",
        bytes[..bytes.len() / 2].to_vec(),
        Some(cfg.clone()),
    )
    .unwrap_err();
    assert!(matches!(err, NinaError::Malformed { .. }), "{err}");
    assert!(err.to_string().contains("truncated.safetensors"), "{err}");
    // Not safetensors at all.
    let err = nina_runtime::NinaModel::from_bytes(
        "junk",
        b"hello world, not a model".to_vec(),
        Some(cfg.clone()),
    )
    .unwrap_err();
    assert!(matches!(err, NinaError::Malformed { .. }), "{err}");
    // Wrong shape: the config says h=32 but the file holds h=16.
    let mut wrong = cfg.clone();
    wrong.affine_dim = 32;
    let err = nina_runtime::NinaModel::from_bytes("m", bytes.clone(), Some(wrong)).unwrap_err();
    match &err {
        NinaError::Shape {
            name,
            expected,
            found,
            ..
        } => {
            assert!(name.contains("nf.layers.1.scale_net.net.0.weight"), "{err}");
            assert_eq!(expected, &vec![32, 291]);
            assert_eq!(found, &vec![16, 291]);
        }
        other => panic!("expected a shape error, got {other}"),
    }
    // Missing tensor: more layers than the file holds.
    let mut more = cfg.clone();
    more.n_layers = 5;
    let err = nina_runtime::NinaModel::from_bytes("m", bytes.clone(), Some(more)).unwrap_err();
    assert!(
        matches!(&err, NinaError::MissingTensor { name, .. } if name == "nf.layers.12.perm"),
        "{err}"
    );
    // Unknown backbone in a config.json.
    let err =
        FlowConfig::from_json(r#"{"backbone":"lstm","n_layers":4,"affine_dim":16}"#).unwrap_err();
    assert!(err.to_string().contains("unknown backbone `lstm`"), "{err}");
    // No config anywhere.
    let err = nina_runtime::NinaModel::from_bytes("m", bytes.clone(), None).unwrap_err();
    assert!(err.to_string().contains("nina.config"), "{err}");
    // A NaN weight and a broken permutation, written into an otherwise valid file.
    let f = TensorFile::from_bytes("m", bytes).unwrap();
    let model = NinaModel::from_tensors(&f, cfg.clone()).unwrap();
    let mut t = model.tensors();
    for (name, tensor) in t.iter_mut() {
        if name == "nf.layers.2.s" {
            tensor.data[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
    }
    let nan_bytes = io::tensors::serialize(&t, Default::default()).unwrap();
    let err = nina_runtime::NinaModel::from_bytes("nan.safetensors", nan_bytes, Some(cfg.clone()))
        .unwrap_err();
    assert!(
        matches!(&err, NinaError::NonFiniteWeight { name, index: 0, .. } if name == "nf.layers.2.s"),
        "{err}"
    );
    let mut t = model.tensors();
    for (name, tensor) in t.iter_mut() {
        if name == "nf.layers.3.perm" {
            tensor.data[0..8].copy_from_slice(&99i64.to_le_bytes());
        }
    }
    let perm_bytes = io::tensors::serialize(&t, Default::default()).unwrap();
    let err =
        nina_runtime::NinaModel::from_bytes("perm.safetensors", perm_bytes, Some(cfg)).unwrap_err();
    assert!(
        matches!(&err, NinaError::Permutation { name, .. } if name == "nf.layers.3.perm"),
        "{err}"
    );
}

/// An executor called around the front door with inputs `Rules::prepare` would refuse stops at once
/// naming the door (it does not check them again as errors).
#[test]
#[should_panic(expected = "run requests through `Policy`")]
fn an_executor_given_unprepared_inputs_panics_naming_the_front_door() {
    let case = load_case("trans-small");
    let mut exec = CpuExec::new(&case.model);
    let _ = exec.inverse(&case.h[1..], case.batch, &case.z, 1);
}

#[test]
fn bad_inputs_are_rejected_by_every_path() {
    // Through the front door, on each path: the executors trust what `Rules::prepare` hands them.
    let case = load_case("trans-small");
    let mut h = case.h.clone();
    h[5] = f32::NAN;
    let paths = [PathKind::Cpu, PathKind::BurnNdarray];
    for path in paths {
        let mut p = Policy::on(case.model.clone(), BackendChoice::Path(path)).unwrap();
        assert_eq!(p.backend().path, path);
        let req = Request::given_noise(&h[..], case.batch, &case.z[..]);
        let err = p.run(req).unwrap_err();
        assert!(
            err.to_string().contains("input `h`") && err.to_string().contains("[0, 5]"),
            "{path}: {err}"
        );
        let req = Request::log_prob(&case.h[..], case.batch, &case.actions[1..]);
        let err = p.run(req).unwrap_err();
        assert!(
            err.to_string().contains("input `actions`") && err.to_string().contains("got 279"),
            "{path}: {err}"
        );
        let req = Request::given_noise(&case.h[..], case.batch + 1, &case.z[..]);
        let err = p.run(req).unwrap_err();
        assert!(err.to_string().contains("input `"), "{path}: {err}");
    }
    let mut p = Policy::new(
        Arc::new(case.model.clone()),
        Box::new(CpuExec::new(&case.model)),
    );
    let err = p
        .sample(&case.h, case.batch, 2, f32::INFINITY, Some(1))
        .unwrap_err();
    assert!(err.to_string().contains("temperature"), "{err}");
}
