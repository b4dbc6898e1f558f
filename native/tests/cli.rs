//! `nina infer` against every reference fixture, through the real binary, on each CPU-side path; and
//! `nina info`'s report. This is the interface people use to check the runtime on their own data.

use nina_runtime::io::TensorFile;
use std::path::PathBuf;
use std::process::Command;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/nina")
}

fn nina(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_nina"))
        .args(args)
        .output()
        .expect("nina runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn worst(got: &[f64], want: &[f64]) -> f64 {
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs() / w.abs().max(1.0))
        .fold(0.0, f64::max)
}

#[test]
fn infer_matches_every_fixture_on_cpu_paths() {
    let tmp = std::env::temp_dir().join(format!("nina-cli-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let mut cases: Vec<_> = std::fs::read_dir(fixtures())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    cases.sort();
    for dir in cases {
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        let expected = TensorFile::open(&dir.join("vectors.safetensors")).unwrap();
        for backend in ["cpu", "burn-ndarray"] {
            let out = tmp.join(format!("{name}-{backend}.safetensors"));
            let (ok, _, err) = nina(&[
                "infer",
                "--model",
                dir.join("model.safetensors").to_str().unwrap(),
                "--input",
                dir.join("vectors.safetensors").to_str().unwrap(),
                "--output",
                out.to_str().unwrap(),
                "--backend",
                backend,
            ]);
            assert!(ok, "{name} {backend}: {err}");
            assert!(err.contains(&format!("backend: {backend}")), "{err}");
            let got = TensorFile::open(&out).unwrap();
            assert_eq!(
                got.metadata().get("nina.path").map(String::as_str),
                Some(backend)
            );
            let mut report = Vec::new();
            for (key, tol) in [("sample", 1e-4), ("latent", 1e-4), ("log_prob", 1e-3)] {
                let shape = expected.shape(key).unwrap();
                let e = worst(
                    &got.f64(key, &shape).unwrap(),
                    &expected.f64(key, &shape).unwrap(),
                );
                report.push(format!("{key} {e:.2e}"));
                assert!(
                    e <= tol,
                    "{name} {backend} {key}: worst relative error {e:.3e} > {tol}"
                );
            }
            println!("{name:<12} {backend:<13} {}", report.join("  "));
        }
    }
}

#[test]
fn info_reports_config_params_and_format() {
    let m = fixtures().join("trans-small/model.safetensors");
    let (ok, out, err) = nina(&["info", m.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.contains("NinA-Transformer K=2 h=32 N=1 heads=4"),
        "{out}"
    );
    assert!(out.contains("params      362696"), "{out}");
    assert!(out.contains("reference state_dict"), "{out}");
    let (ok, out, _) = nina(&["info", "nina-transformer", "--json"]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["params"], 38_743_304);
    assert_eq!(v["config"]["backbone"], "trans");
}

#[test]
fn bad_invocations_fail_with_a_message_not_a_panic() {
    let (ok, _, err) = nina(&["info", "/nonexistent/model.safetensors"]);
    assert!(
        !ok && err.contains("cannot read /nonexistent/model.safetensors"),
        "{err}"
    );
    let dir = fixtures().join("mlp-small");
    let (ok, _, err) = nina(&[
        "infer",
        "--model",
        dir.join("model.safetensors").to_str().unwrap(),
        "--input",
        dir.join("model.safetensors").to_str().unwrap(),
        "--output",
        "/tmp/never.safetensors",
        "--backend",
        "cpu",
    ]);
    assert!(!ok && err.contains("missing tensor `h`"), "{err}");
    let (ok, _, err) = nina(&[
        "infer",
        "--model",
        "nina-mlp",
        "--input",
        "x",
        "--output",
        "y",
        "--backend",
        "tpu",
    ]);
    assert!(!ok && err.contains("unknown backend `tpu`"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bench_writes_records_that_merge_and_plot() {
    let tmp = std::env::temp_dir().join(format!("nina-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let a = tmp.join("a.json");
    let (ok, out, err) = nina(&[
        "bench",
        "--models",
        "nina-mlp",
        "--paths",
        "cpu,burn-ndarray",
        "--batch",
        "1,2",
        "--runs",
        "2",
        "--json",
        a.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("| nina-mlp | cpu |") && out.contains("cpu vs burn-ndarray"),
        "{out}"
    );
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&a).unwrap()).unwrap();
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), 4);
    for r in results {
        for key in [
            "model",
            "path",
            "adapter",
            "batch",
            "first_call_ms",
            "median_ms",
            "p90_ms",
            "per_sample_us",
            "dispatches",
            "submissions",
            "max_abs_diff",
        ] {
            assert!(!r[key].is_null(), "record lacks {key}: {r}");
        }
        assert_eq!(r["status"], "ok", "{r}");
        assert!(r["max_abs_diff"].as_f64().unwrap() < 1e-3);
    }
    assert!(v["machine"]["cores"].as_u64().unwrap() >= 1 && v["adapters"].is_array());
    let svg = tmp.join("m.svg");
    let (ok, out, err) = nina(&[
        "bench",
        "--merge",
        a.to_str().unwrap(),
        a.to_str().unwrap(),
        "--svg",
        svg.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert_eq!(
        out.matches("| nina-mlp | cpu | cpu | cpu | 1 |").count(),
        2,
        "{out}"
    );
    assert!(std::fs::read_to_string(&svg).unwrap().starts_with("<svg"));
    let (ok, _, err) = nina(&["bench", "--merge", svg.to_str().unwrap()]);
    assert!(!ok && err.contains("not a nina bench JSON file"), "{err}");
}

#[test]
fn adapters_lists_the_cpu_path() {
    let (ok, out, err) = nina(&["adapters", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["cpu"]["threads"].as_u64().unwrap() >= 1);
    for a in v["adapters"].as_array().unwrap() {
        assert!(
            a["name"].is_string()
                && a["limits"]["max_compute_invocations_per_workgroup"]
                    .as_u64()
                    .unwrap()
                    >= 256
        );
    }
}
