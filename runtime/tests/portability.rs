//! Portability checked without the machines: every kernel, in every specialisation the runtime makes
//! for the shipped models, the reference fixtures and the paper's presets, is translated by naga's own
//! back ends to MSL (Metal), HLSL (DX12), SPIR-V (Vulkan) and GLSL (GL / GLES), and its workgroup size
//! and workgroup memory are checked against WebGPU's default limits and Metal's threadgroup limits. A
//! kernel that would fail on a Mac, on Windows or in a browser fails here first.

mod common;

use naga::back::{glsl, hlsl, msl, spv};
use naga::valid::{Capabilities, ValidationFlags, Validator};
use nina_runtime::exec::wgsl::{shaders, specialised_sources};
use nina_runtime::FlowConfig;
use std::path::PathBuf;

/// WebGPU's default limits (what a page gets without asking for more).
const WEBGPU_INVOCATIONS: u32 = 256;
const WEBGPU_SIZE: [u32; 3] = [256, 256, 64];
const WEBGPU_WORKGROUP_BYTES: u32 = 16 * 1024;
/// Metal: threads per threadgroup (1024 on every Apple GPU since A11 / M1) and threadgroup memory.
const METAL_THREADS: u32 = 1024;
const METAL_THREADGROUP_BYTES: u32 = 32 * 1024;

/// Every model shape the runtime specialises kernels for in this repository.
fn configs() -> Vec<(String, FlowConfig)> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut out = vec![
        ("preset nina-mlp".to_string(), FlowConfig::nina_mlp()),
        (
            "preset nina-transformer".to_string(),
            FlowConfig::nina_transformer(),
        ),
    ];
    for name in common::cases() {
        out.push((
            format!("fixture {name}"),
            common::load_case(&name).model.config,
        ));
    }
    for e in std::fs::read_dir(root.join("models")).unwrap().flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "safetensors") {
            if let Ok(m) = nina_runtime::NinaModel::open(&p, None) {
                out.push((
                    format!("model {}", p.file_name().unwrap().to_string_lossy()),
                    m.config,
                ));
            }
        }
    }
    out
}

fn workgroup_bytes(module: &naga::Module) -> u32 {
    let gctx = module.to_ctx();
    module
        .global_variables
        .iter()
        .filter(|(_, g)| g.space == naga::AddressSpace::WorkGroup)
        .map(|(_, g)| module.types[g.ty].inner.size(gctx))
        .sum()
}

/// Translates one kernel to every back end and checks its limits; the error names what failed.
fn check(label: &str, src: &str) -> Result<(), String> {
    let module = naga::front::wgsl::parse_str(src)
        .map_err(|e| format!("{label}: {}", e.emit_to_string(src)))?;
    let info = Validator::new(ValidationFlags::all(), Capabilities::empty())
        .validate(&module)
        .map_err(|e| {
            format!(
                "{label}: validation (no optional capabilities): {}",
                e.emit_to_string(src)
            )
        })?;
    let wg_bytes = workgroup_bytes(&module);
    if wg_bytes > WEBGPU_WORKGROUP_BYTES {
        return Err(format!(
            "{label}: {wg_bytes} bytes of workgroup memory, past WebGPU's default of {WEBGPU_WORKGROUP_BYTES}"
        ));
    }
    assert!(wg_bytes <= METAL_THREADGROUP_BYTES);
    for ep in &module.entry_points {
        let [x, y, z] = ep.workgroup_size;
        let n = x * y * z;
        if n > WEBGPU_INVOCATIONS || x > WEBGPU_SIZE[0] || y > WEBGPU_SIZE[1] || z > WEBGPU_SIZE[2]
        {
            return Err(format!(
                "{label} `{}`: workgroup {x}x{y}x{z} = {n} invocations, past WebGPU's defaults ({WEBGPU_INVOCATIONS}, {WEBGPU_SIZE:?})",
                ep.name
            ));
        }
        assert!(n <= METAL_THREADS);
    }
    // Metal.
    let msl_opts = msl::Options {
        lang_version: (2, 1),
        fake_missing_bindings: true,
        ..Default::default()
    };
    msl::write_string(&module, &info, &msl_opts, &msl::PipelineOptions::default())
        .map_err(|e| format!("{label}: MSL: {e}"))?;
    // DX12.
    let mut out = String::new();
    let hlsl_opts = hlsl::Options {
        fake_missing_bindings: true,
        ..Default::default()
    };
    hlsl::Writer::new(&mut out, &hlsl_opts, &hlsl::PipelineOptions::default())
        .write(&module, &info, None)
        .map_err(|e| format!("{label}: HLSL: {e}"))?;
    // Vulkan.
    spv::write_vec(&module, &info, &spv::Options::default(), None)
        .map_err(|e| format!("{label}: SPIR-V: {e}"))?;
    // GL (desktop 4.3) and GLES 3.1, one entry point at a time.
    for ep in &module.entry_points {
        for version in [
            glsl::Version::Desktop(430),
            glsl::Version::Embedded {
                version: 310,
                is_webgl: false,
            },
        ] {
            let opts = glsl::Options {
                version,
                ..Default::default()
            };
            let pipe = glsl::PipelineOptions {
                shader_stage: ep.stage,
                entry_point: ep.name.clone(),
                multiview: None,
            };
            let mut out = String::new();
            glsl::Writer::new(&mut out, &module, &info, &opts, &pipe, Default::default())
                .and_then(|mut w| w.write().map(|_| ()))
                .map_err(|e| format!("{label} `{}`: GLSL {version:?}: {e}", ep.name))?;
        }
    }
    Ok(())
}

#[test]
fn every_kernel_translates_to_every_backend_within_the_limits() {
    let mut failures = Vec::new();
    let mut n = 0;
    let mut names = std::collections::BTreeSet::new();
    for (what, cfg) in configs() {
        for (name, src) in specialised_sources(&cfg).unwrap() {
            names.insert(name.split(' ').next().unwrap_or(&name).to_string());
            if let Err(e) = check(&format!("{name} for {what}"), &src) {
                failures.push(e);
            }
            n += 1;
        }
    }
    // The bare round-trip probe, as compiled in.
    let (_, probe) = shaders::KERNELS
        .iter()
        .find(|(n, _)| *n == "probe.wgsl")
        .unwrap();
    if let Err(e) = check("probe.wgsl", &shaders::with_prelude("probe.wgsl", probe)) {
        failures.push(e);
    }
    names.insert("probe.wgsl".into());
    // Every kernel file the runtime compiles in was covered.
    for (kernel, _) in shaders::KERNELS {
        assert!(
            names.contains(*kernel),
            "{kernel} was never specialised here"
        );
    }
    eprintln!(
        "{} kernel specialisations x (MSL, HLSL, SPIR-V, GLSL 430, GLSL ES 310) checked",
        n + 1
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
