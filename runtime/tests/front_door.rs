//! The policy layer is the only way in: no front end (the CLI and server in native/, the browser
//! binding in web/, the Python package in python/) calls an executor, draws noise, checks inputs or
//! clamps actions itself. Those rules live once, in runtime/src/policy; a front end that reaches past
//! it fails here, naming the file and line.

use std::path::{Path, PathBuf};

/// What only the policy layer may use: executors and their calls, the noise generator, the raw input
/// checks, the clamp, executor construction, the encoder called directly.
const FORBIDDEN: &[(&str, &str)] = &[
    ("Executor", "the executor trait"),
    ("CpuExec", "the CPU executor"),
    ("WgslExec", "the fused-kernel executor"),
    ("BurnExec", "the burn executor"),
    ("select::build", "executor construction"),
    (".inverse(", "an executor call"),
    (".forward(", "an executor call"),
    ("inverse_async", "an executor call"),
    ("forward_async", "an executor call"),
    ("gaussian_noise", "the noise rule"),
    ("seeded_noise", "the noise rule"),
    ("check_io", "the input checks"),
    ("check_finite", "the input checks"),
    ("clamp(-1.0, 1.0)", "the final clamp"),
    (
        ".encode(",
        "the observation encoder (the policy's encoder rule runs it)",
    ),
];

fn front_ends() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    ["native/src", "web/src", "python/src"]
        .iter()
        .map(|d| root.join(d))
        .filter(|d| d.is_dir())
        .collect()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Every line of `files` (comments left out) that uses one of `patterns`, as `file:line: ...`.
fn scan(files: &[PathBuf], patterns: &[(&str, &str)]) -> Vec<String> {
    let mut found = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for (pat, what) in patterns {
                if code.contains(pat) {
                    let at = format!("{}:{}", f.display(), i + 1);
                    found.push(format!("{at}: `{pat}` ({what}): {}", line.trim()));
                }
            }
        }
    }
    found
}

#[test]
fn front_ends_go_through_the_policy_layer() {
    let dirs = front_ends();
    assert!(
        dirs.len() >= 2,
        "expected at least native/src and web/src, found {dirs:?}"
    );
    let mut files = Vec::new();
    for d in &dirs {
        rust_files(d, &mut files);
    }
    assert!(files.len() >= 10, "too few front-end files: {files:?}");
    let found = scan(&files, FORBIDDEN);
    assert!(
        found.is_empty(),
        "front ends must go through nina_runtime::policy:\n{}",
        found.join("\n")
    );
}

/// The only parts of `nina_runtime::exec` a front end names: the GPU device and its diagnostic probe
/// (a window or a page shares the policy's device), the CPU path's thread count `nina adapters`
/// reports, the browser's helper threads (a Web Worker serves as one) and the FMA peak probe `nina
/// bench` prints (`nina bench` times every path, FLOWER's included, through `Policy`). Everything else a front end needs of the execution
/// layer (the backend a result came from, path names, the backend choice) `nina_runtime::policy`
/// re-exports.
const EXEC_ALLOWED: &[&str] = &[
    "nina_runtime::exec::wgsl::gpu",
    "nina_runtime::exec::wgsl::Probe",
    "nina_runtime::exec::cpu::default_threads",
    "nina_runtime::exec::cpu::serve_as_helper",
    "nina_runtime::exec::cpu::free_helpers",
    "nina_runtime::exec::cpu::helper_jobs",
    "nina_runtime::exec::cpu::peak",
];

#[test]
fn front_ends_import_the_policy_layer_not_the_executors() {
    let mut files = Vec::new();
    // Every crate above the runtime, the training crate's evaluation included.
    let train = Path::new(env!("CARGO_MANIFEST_DIR")).join("../train/src");
    for d in front_ends().iter().chain([&train]) {
        rust_files(d, &mut files);
    }
    assert!(
        files.iter().any(|f| f.ends_with("eval.rs")),
        "train/src not scanned"
    );
    let mut found = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for (at, _) in code.match_indices("nina_runtime::exec") {
                if !EXEC_ALLOWED.iter().any(|a| code[at..].starts_with(a)) {
                    found.push(format!("{}:{}: {}", f.display(), i + 1, line.trim()));
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "front ends import these from nina_runtime::policy (or the device from exec::wgsl::gpu):\n{}",
        found.join("\n")
    );
}

/// What the training crate may not use: it trains burn modules (their `forward` and `inverse` are its
/// business), but it evaluates exported models as users run them, through `Policy`, never an executor.
const TRAIN_FORBIDDEN: &[(&str, &str)] = &[
    ("Executor", "the executor trait"),
    ("CpuExec", "the CPU executor"),
    ("WgslExec", "the fused-kernel executor"),
    ("BurnExec", "the burn executor"),
    ("select::build", "executor construction"),
    ("check_io", "the input checks"),
    ("check_finite", "the input checks"),
];

#[test]
fn the_training_crate_evaluates_through_the_policy_layer() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../train/src");
    let mut files = Vec::new();
    rust_files(&dir, &mut files);
    assert!(
        files.iter().any(|f| f.ends_with("eval.rs")),
        "no train/src/eval.rs in {files:?}"
    );
    let found = scan(&files, TRAIN_FORBIDDEN);
    assert!(
        found.is_empty(),
        "the training crate must evaluate through nina_runtime::Policy:\n{}",
        found.join("\n")
    );
}

/// The guard itself finds what it looks for (so a renamed directory cannot make it pass vacuously).
#[test]
fn the_guard_sees_a_violation() {
    let line = "    let out = exec.inverse(&h, 1, &z, n)?;";
    assert!(FORBIDDEN
        .iter()
        .any(|(p, _)| line.split("//").next().unwrap().contains(p)));
}
