//! The benchmark's records and results file (docs/benchmarks.md): stable names, so files from several
//! machines merge, and the machine and versions each file was measured on.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Record {
    pub model: String,
    pub path: String,
    pub adapter: String,
    /// Vulkan, Metal, Dx12, Gl, BrowserWebGpu, or cpu.
    pub api: String,
    /// Host that produced the record (set for merged files).
    #[serde(default)]
    pub machine: String,
    pub batch: usize,
    /// Building the executor: weight upload, pipeline compile.
    pub setup_ms: f64,
    /// The first call after setup (includes lazy compilation and autotuning).
    pub first_call_ms: f64,
    pub median_ms: f64,
    pub p10_ms: f64,
    pub p90_ms: f64,
    /// median / batch.
    pub per_sample_us: f64,
    pub runs: usize,
    /// Compute dispatches and queue submissions per call (fused path; 0 = not counted: burn paths).
    pub dispatches: usize,
    pub submissions: usize,
    /// max |output - reference output| on the same inputs (reference: burn-ndarray).
    pub max_abs_diff: f64,
    /// "ok", "mismatch" (outputs disagree with the reference), or why it did not run.
    pub status: String,
    /// Every timed call, ms, in the order run (the figures above are taken from these).
    #[serde(default)]
    pub samples_ms: Vec<f64>,
    /// What this record's outputs were checked against (`burn-ndarray`, `cpu`, or `wasm32 cpu` in the
    /// browser benchmark page).
    #[serde(default)]
    pub reference: String,
    /// GFLOP of one call as the fast paths compute it (`NinaModel::sampling_flops`; 0 = not counted:
    /// FLOWER). The table reads a peer's from the nina record of the same model and batch.
    #[serde(default)]
    pub gflop: f64,
    /// CPU threads the path may use (the CPU path's `NINA_CPU_THREADS` or core count; a peer's
    /// intra-op threads); 0 = not a CPU path.
    #[serde(default)]
    pub threads: usize,
}

/// The machine's FMA peak on `threads` threads (`nina_runtime::exec::cpu::peak`), measured where
/// the records were.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PeakRecord {
    pub machine: String,
    pub threads: usize,
    pub gflops: f64,
    pub kernel: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub os: String,
    pub hostname: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BenchFile {
    pub machine: Machine,
    pub adapters: Vec<nina_runtime::policy::AdapterInfo>,
    pub versions: serde_json::Value,
    pub date: String,
    /// The source revision that produced the file (git describe, or the page's build), when known.
    #[serde(default)]
    pub revision: String,
    /// Where it ran when not a native `nina bench` (the browser benchmark page: its user agent).
    #[serde(default)]
    pub runner: String,
    /// The FMA peak on 1 thread and on the CPU path's thread count (absent in older files).
    #[serde(default)]
    pub fma_peak: Vec<PeakRecord>,
    pub results: Vec<Record>,
}

pub fn machine() -> Machine {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    Machine {
        cpu,
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        os: format!("{} {}", std::env::consts::OS, std::env::consts::ARCH),
        hostname: std::fs::read_to_string("/etc/hostname")
            .map(|s| s.trim().to_string())
            .unwrap_or_default(),
    }
}

pub fn versions() -> serde_json::Value {
    serde_json::json!({
        "nina": env!("CARGO_PKG_VERSION"),
        "burn": "0.21.0",
        "wgpu": "29.0.4",
        "profile": if cfg!(debug_assertions) { "debug" } else { "release" },
    })
}

pub fn now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    format!("unix {secs}")
}
