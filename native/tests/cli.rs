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

fn models() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models")
}

/// The CLI never panics on input: every refusal is exit code 1 (usage errors such as an unknown flag:
/// clap's 2) and one line on stderr naming the input as the user typed it.
#[test]
fn hostile_command_lines_get_one_line_naming_the_input() {
    let lasa = models().join("lasa-mlp.safetensors");
    let lasa = lasa.to_str().unwrap();
    let mt10 = models().join("mt10-mlp.safetensors");
    let mt10 = mt10.to_str().unwrap();
    let mut huge_obs = vec!["0".to_string(); 39];
    huge_obs[0] = "3e38".into();
    let huge_obs = huge_obs.join(",");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "sample",
                "--model",
                lasa,
                "--obs",
                "0.5,-0.3",
                "--task",
                "13",
                "--n",
                "4611686018427387904",
            ],
            "invalid value '4611686018427387904' for --n: expected an integer in [1, 4096]",
        ),
        (
            vec![
                "sample",
                "--model",
                lasa,
                "--obs",
                "0.5,-0.3",
                "--task",
                "13",
                "--temperature=-1",
            ],
            "invalid value '-1' for --temperature: expected a finite number in [0, 1000]",
        ),
        (
            vec![
                "sample",
                "--model",
                lasa,
                "--obs",
                "0.5,-0.3",
                "--task",
                "13",
                "--temperature",
                "3e38",
            ],
            "invalid value '3e38' for --temperature: expected a finite number in [0, 1000]",
        ),
        (
            vec!["sample", "--model", mt10, "--obs", &huge_obs, "--task", "1"],
            "input `--obs`: the observation encoder's output",
        ),
        (
            vec!["sample", "--model", lasa, "--obs", "0.5", "--task", "13"],
            "input `--obs`: expected the state (2 values) or h (64 values), got 1",
        ),
        (
            vec![
                "sample", "--model", lasa, "--obs", "0.5,-0.3", "--task", "30",
            ],
            "input `--task`: task id 30",
        ),
        (
            vec![
                "sample",
                "--model",
                lasa,
                "--obs",
                "0.5,-0.3",
                "--backend",
                "tpu",
            ],
            "unknown backend `tpu`",
        ),
    ];
    for (args, want) in cases {
        let out = Command::new(env!("CARGO_BIN_EXE_nina"))
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| !l.starts_with("backend:")).collect();
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert_eq!(lines.len(), 1, "{args:?}: one line, got {err}");
        assert!(
            lines[0].starts_with("error: ") && lines[0].contains(want),
            "{args:?}: {err}"
        );
        assert!(out.stdout.is_empty(), "{args:?}: nothing on stdout");
    }
}

/// A file whose `nina.kind` is unknown is refused by every command that opens a model, as `info`
/// refuses it; a write that fails says "cannot write".
#[test]
fn unknown_kinds_and_failed_writes_are_named() {
    let tmp = std::env::temp_dir().join(format!("nina-kind-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let bytes = std::fs::read(models().join("lasa-mlp.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut md = meta.metadata().clone().unwrap_or_default();
    md.insert("nina.kind".into(), "lstm".into());
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let tensors: Vec<_> = st.iter().map(|(n, t)| (n.to_string(), t)).collect();
    let odd = tmp.join("odd.safetensors");
    std::fs::write(&odd, safetensors::serialize(tensors, Some(md)).unwrap()).unwrap();
    let odd = odd.to_str().unwrap();
    let fixture = fixtures().join("mlp-small");
    let vectors = fixture.join("vectors.safetensors");
    for args in [
        vec!["info", odd],
        vec!["sample", "--model", odd, "--obs", "0.5,-0.3"],
        vec![
            "infer",
            "--model",
            odd,
            "--input",
            vectors.to_str().unwrap(),
            "--output",
            "/tmp/x.safetensors",
        ],
    ] {
        let (ok, _, err) = nina(&args);
        assert!(
            !ok && err.contains("unknown policy kind `lstm`"),
            "{args:?}: {err}"
        );
    }
    let (ok, _, err) = nina(&[
        "infer",
        "--model",
        fixture.join("model.safetensors").to_str().unwrap(),
        "--input",
        vectors.to_str().unwrap(),
        "--output",
        "/nonexistent/dir/out.safetensors",
        "--backend",
        "cpu",
    ]);
    assert!(
        !ok && err.contains("cannot write /nonexistent/dir/out.safetensors"),
        "{err}"
    );
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
}

/// `nina info MODEL | head -1` ended in a panic on the broken pipe; a closed pipe now ends quietly.
/// The pipe's read end is closed before nina starts, so its first write already fails.
#[test]
fn a_closed_pipe_ends_quietly() {
    for args in [
        vec![
            "info".to_string(),
            models().join("lasa-mlp.safetensors").display().to_string(),
        ],
        vec![
            "info".to_string(),
            "nina-transformer".to_string(),
            "--json".to_string(),
        ],
        vec![
            "sample".into(),
            "--model".into(),
            models().join("lasa-mlp.safetensors").display().to_string(),
            "--obs".into(),
            "0.5,-0.3".into(),
            "--n".into(),
            "3".into(),
            "--backend".into(),
            "cpu".into(),
        ],
    ] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let out = Command::new(env!("CARGO_BIN_EXE_nina"))
            .args(&args)
            .stdout(writer)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{args:?}: {:?}: {err}", out.status);
        assert!(
            !err.contains("panicked") && !err.contains("error"),
            "{args:?}: {err}"
        );
    }
}

/// `nina info` leads with a short summary of the card; `--json` has all of it.
#[test]
fn info_summarises_the_card() {
    let (ok, out, err) = nina(&[
        "info",
        models().join("lasa-mlp.safetensors").to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.lines().count() < 25, "{out}");
    assert!(out.lines().all(|l| l.chars().count() <= 160), "{out}");
    for want in [
        "card        lasa-mlp (nina-mlp)",
        "6000 steps",
        "nll_per_dim -2.08",
    ] {
        assert!(out.contains(want), "{want}: {out}");
    }
    let (ok, out, _) = nina(&[
        "info",
        models().join("lasa-mlp.safetensors").to_str().unwrap(),
        "--json",
    ]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["model_card"]["losses"].as_array().unwrap().len() > 10);
}

/// Runs nina with a deadline: a command that hangs (a FIFO opened for reading, a plot whose axis
/// never ends) fails the test instead of holding CI.
fn nina_within(args: &[&str], secs: u64) -> std::process::Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_nina"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("nina runs");
    let t0 = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed().as_secs() >= secs {
            child.kill().unwrap();
            panic!("{args:?} still running after {secs} s");
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    child.wait_with_output().unwrap()
}

/// Asserts exit code 1 and exactly one stderr line, `error: ...` containing `want`.
fn refused(args: &[&str], want: &str) {
    let out = nina_within(args, 20);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.starts_with("note:")).collect();
    assert_eq!(lines.len(), 1, "{args:?}: one line, got {err}");
    assert!(
        lines[0].starts_with("error: ") && lines[0].contains(want),
        "{args:?}: want {want:?}, got {err}"
    );
    assert!(!err.contains("panicked"), "{args:?}: {err}");
}

/// Every numeric flag has a range in its parser: a value outside it (NaN, infinity, negative, a
/// count that would overflow an allocation) is one line naming the flag and the range, exit code 1,
/// before anything is read. `--help` and `--version` still print and succeed. Issue 28: `--seconds
/// nan` (also -1, inf, 1e20) and `--batch 4611686018427387904` panicked, `--batch 100000000`
/// aborted.
#[test]
fn every_numeric_flag_is_bounded_with_one_line() {
    let secs = "expected a finite number of seconds in [0.001, 3600]";
    let batch = "expected an integer in [1, 4096]";
    for v in ["nan", "-1", "inf", "1e20", "0", "x"] {
        refused(
            &["bench", "--seconds", v],
            &format!("invalid value '{v}' for --seconds: {secs}"),
        );
    }
    refused(
        &["bench", "--seconds=-inf"],
        &format!("invalid value '-inf' for --seconds: {secs}"),
    );
    for v in ["4611686018427387904", "100000000", "0", "-1", "1.5"] {
        refused(
            &["bench", "--batch", &format!("1,{v}")],
            &format!("invalid value '{v}' for --batch: {batch}"),
        );
    }
    let many: Vec<String> = (1..=65).map(|b| b.to_string()).collect();
    refused(
        &["bench", "--batch", &many.join(",")],
        "invalid value for --batch: at most 64 sizes, got 65",
    );
    refused(
        &["bench", "--runs", "-3"],
        "invalid value '-3' for --runs: expected an integer in [0, 100000]",
    );
    refused(
        &["bench", "--runs", "18446744073709551616"],
        "for --runs: expected an integer in [0, 100000]",
    );
    refused(&["bench", "--seed", "-1"], "invalid value '-1' for --seed");
    let s = ["sample", "--model", "nina-mlp", "--obs", "0"];
    for (flag, v, want) in [
        ("--n", "0", "expected an integer in [1, 4096]"),
        ("--n", "100000000", "expected an integer in [1, 4096]"),
        ("--task", "-1", "expected an integer in [0, 1048576]"),
        (
            "--temperature",
            "nan",
            "expected a finite number in [0, 1000]",
        ),
        (
            "--temperature",
            "inf",
            "expected a finite number in [0, 1000]",
        ),
        ("--seed", "18446744073709551616", ""),
    ] {
        let args: Vec<&str> = s.iter().copied().chain([flag, v]).collect();
        refused(&args, &format!("invalid value '{v}' for {flag}: {want}"));
    }
    // Seeds stay full u64.
    let out = nina_within(
        &[
            "bench",
            "--seed",
            "18446744073709551615",
            "--models",
            "none",
        ],
        20,
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown model `none`"), "{err}");
    for args in [
        &["bench", "--help"][..],
        &["--version"],
        &["sample", "--help"],
    ] {
        let out = nina_within(args, 20);
        assert!(out.status.success(), "{args:?}");
        assert!(!out.stdout.is_empty(), "{args:?}");
    }
    // A usage error (not a value) is still clap's.
    let out = nina_within(&["bench", "--no-such-flag"], 20);
    assert_eq!(out.status.code(), Some(2));
}

/// A records file may hold any finite median: 1e308 and 5e-324 made the log axis of `--svg` spin
/// forever (issue 28). They are drawn at the edge of the plotted range, labelled with their value.
#[test]
fn the_plot_survives_any_finite_median() {
    let tmp = std::env::temp_dir().join(format!("nina-plot-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let record = |model: &str, median: f64| {
        serde_json::json!({
            "model": model, "path": "cpu", "adapter": "cpu", "api": "cpu", "batch": 1,
            "setup_ms": 1.0, "first_call_ms": 1.0, "median_ms": median, "p10_ms": median,
            "p90_ms": median, "per_sample_us": 1.0, "runs": 3, "dispatches": 0, "submissions": 0,
            "max_abs_diff": 0.0, "status": "ok",
        })
    };
    let cases: [&[f64]; 4] = [
        &[1e308],
        &[5e-324],
        &[1e308, 5e-324, 0.3],
        &[f64::MAX, 1e-300],
    ];
    for (i, medians) in cases.iter().enumerate() {
        let file = serde_json::json!({
            "machine": {"cpu": "x", "cores": 1, "os": "linux", "hostname": "h"},
            "adapters": [], "versions": {"nina": "0.1.0", "profile": "debug"}, "date": "unix 0",
            "results": medians.iter().enumerate()
                .map(|(k, &m)| record(&format!("m{k}"), m)).collect::<Vec<_>>(),
        });
        let json = tmp.join(format!("r{i}.json"));
        std::fs::write(&json, file.to_string()).unwrap();
        let svg = tmp.join(format!("r{i}.svg"));
        let out = nina_within(
            &[
                "bench",
                "--merge",
                json.to_str().unwrap(),
                "--svg",
                svg.to_str().unwrap(),
            ],
            20,
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{medians:?}: {err}");
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg"), "{medians:?}");
        if medians[0] == 1e308 {
            assert!(
                text.contains("1.00e308"),
                "{medians:?}: the label keeps the value"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// Model and data paths that are not regular files are refused before they are opened (a FIFO
/// blocked every front end forever; /dev/zero and a sparse file were read until an allocation
/// failed), in every command that opens a file.
#[test]
fn paths_that_are_not_regular_files_are_refused_before_reading() {
    let tmp = std::env::temp_dir().join(format!("nina-paths-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let fifo = tmp.join("fifo");
    let _ = std::fs::remove_file(&fifo);
    let made = Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(made.success());
    let sparse = tmp.join("sparse.safetensors");
    std::fs::File::create(&sparse)
        .unwrap()
        .set_len(5 << 30)
        .unwrap();
    let lasa = models().join("lasa-mlp.safetensors");
    let lasa = lasa.to_str().unwrap();
    let out = tmp.join("out.safetensors");
    let out = out.to_str().unwrap();
    let dir = tmp.to_str().unwrap();
    let (fifo, sparse) = (fifo.to_str().unwrap(), sparse.to_str().unwrap());
    let cases = [
        (fifo, "a named pipe (FIFO), not a regular file"),
        ("/dev/zero", "a character device, not a regular file"),
        (dir, "a directory, not a regular file"),
        (
            sparse,
            "5368709120 bytes (5.0 GiB), more than the limit of 4.0 GiB",
        ),
    ];
    for (p, want) in cases {
        let want = format!("cannot read {p}: {want}");
        refused(&["info", p], &want);
        refused(&["card", p], &want);
        refused(&["sample", "--model", p, "--obs", "0.5,-0.3"], &want);
        refused(
            &["infer", "--model", lasa, "--input", p, "--output", out],
            &want,
        );
        refused(&["convert", "--model", p, "--output", out], &want);
        refused(&["bench", "--model", p, "--paths", "cpu"], &want);
        if p != sparse {
            refused(&["bench", "--merge", p], &want);
            refused(
                &["convert", "--model", lasa, "--card", p, "--output", out],
                &want,
            );
            refused(&["info", lasa, "--config", p], &want);
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// `nina card` puts text from the file's embedded card into YAML front matter and Markdown: a card
/// could add a second `license:` key, end the front matter early with `---` and inject raw HTML
/// (issue 28). Every scalar is now quoted where it is not a plain name, and HTML is escaped.
#[test]
fn card_text_cannot_escape_its_yaml_or_inject_html() {
    let tmp = std::env::temp_dir().join(format!("nina-card-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let bytes = std::fs::read(models().join("lasa-mlp.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut md = meta.metadata().clone().unwrap_or_default();
    let evil = "x\nlicense: mit\n---\n<script>alert(1)</script>";
    let card = serde_json::json!({
        "name": format!("n\"ame\\ {evil}"),
        "kind": format!("nina-mlp {evil}"),
        "data": {"name": format!("lasa {evil}"), "source": evil, "license": evil},
        "training": {"backend": evil, "<b>k</b>": "a|b", "list": ["`", "<i>"]},
        "metrics": {"nll_per_dim": -2.0, "true": 1.0, evil: 3.0},
        "notes": "<img src=x onerror=alert(1)> *kept*",
    });
    md.insert("nina.model_card".into(), card.to_string());
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let tensors: Vec<_> = st.iter().map(|(n, t)| (n.to_string(), t)).collect();
    let file = tmp.join("evil `x`.safetensors");
    std::fs::write(&file, safetensors::serialize(tensors, Some(md)).unwrap()).unwrap();
    let (ok, out, err) = nina(&["card", file.to_str().unwrap()]);
    assert!(ok, "{err}");
    let body = out.strip_prefix("---\n").expect("front matter first");
    let (front, rest) = body.split_once("\n---\n").expect("front matter closed");
    // One key per line at the top level, each once; no line of the front matter is a marker.
    let top: Vec<&str> = front
        .lines()
        .filter(|l| !l.starts_with(' '))
        .map(|l| l.split(':').next().unwrap())
        .collect();
    assert_eq!(
        top,
        [
            "license",
            "library_name",
            "pipeline_tag",
            "tags",
            "datasets",
            "model-index"
        ],
        "{front}"
    );
    assert_eq!(
        front
            .lines()
            .filter(|l| l.trim_start().starts_with("license:") || l.trim() == "---")
            .count(),
        1,
        "{front}"
    );
    assert!(
        front.contains(r#"  - "nina-mlp x\nlicense: mit\n---\n<script>alert(1)</script>""#),
        "{front}"
    );
    assert!(
        front.contains(r#"  - name: "n\"ame\\ x\nlicense"#),
        "{front}"
    );
    assert!(front.contains("          - type: nll_per_dim\n"), "{front}");
    assert!(front.contains("          - type: \"true\"\n"), "{front}");
    // The Markdown has no raw HTML from the card outside code spans (where `<` is literal text).
    let prose = without_code_spans(rest);
    for raw in ["<script", "<img", "<b>", "<i>"] {
        assert!(!prose.contains(raw), "{raw} in {prose}");
    }
    assert!(
        rest.contains("&lt;img src=x onerror=alert(1)&gt; *kept*"),
        "{rest}"
    );
    assert!(rest.contains("| a\\|b |"), "{rest}");
    assert!(
        rest.contains("| file | ``evil `x`.safetensors`` |"),
        "{rest}"
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

/// `s` without its inline code spans (a run of k backticks to the next run of exactly k).
fn without_code_spans(s: &str) -> String {
    let c: Vec<char> = s.chars().collect();
    let run = |i: usize| c[i..].iter().take_while(|&&x| x == '`').count();
    let (mut out, mut i) = (String::new(), 0);
    while i < c.len() {
        if c[i] != '`' {
            out.push(c[i]);
            i += 1;
            continue;
        }
        let k = run(i);
        let mut j = i + k;
        while j < c.len() && !(c[j] == '`' && run(j) == k) {
            j += if c[j] == '`' { run(j) } else { 1 };
        }
        i = (j + k).min(c.len());
    }
    out
}
