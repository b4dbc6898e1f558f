//! `nina adapters`: every wgpu adapter on this machine with the limits our kernels depend on, and the
//! CPU path, and which one `--backend auto` would take.

use anyhow::Result;
use nina_runtime::exec::wgsl::gpu;

#[derive(clap::Args)]
pub struct Args {
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let (_inst, adapters) = gpu::enumerate();
    let auto = gpu::shared(None, false);
    let auto_name = auto.as_ref().ok().map(|g| g.info.clone());
    let mut rows = Vec::new();
    for (i, ad) in adapters.iter().enumerate() {
        let info = gpu::adapter_info(ad);
        let l = ad.limits();
        let f16 = ad.features().contains(wgpu::Features::SHADER_F16);
        rows.push(serde_json::json!({
            "index": i,
            "name": info.name,
            "backend": info.backend,
            "device_type": info.device_type,
            "driver": info.driver,
            "software": gpu::is_software(ad),
            "shader_f16": f16,
            "auto_choice": auto_name.as_ref() == Some(&info),
            "limits": {
                "max_compute_workgroup_storage_size": l.max_compute_workgroup_storage_size,
                "max_compute_invocations_per_workgroup": l.max_compute_invocations_per_workgroup,
                "max_compute_workgroups_per_dimension": l.max_compute_workgroups_per_dimension,
                "max_storage_buffer_binding_size": l.max_storage_buffer_binding_size,
                "max_storage_buffers_per_shader_stage": l.max_storage_buffers_per_shader_stage,
                "min_uniform_buffer_offset_alignment": l.min_uniform_buffer_offset_alignment,
            },
        }));
    }
    let threads = nina_runtime::exec::cpu::default_threads();
    let cpu = serde_json::json!({
        "path": "cpu",
        "threads": threads,
        "avx2_fma": cfg!(target_arch = "x86_64") && has_avx2_fma(),
        "auto_choice": auto_name.is_none(),
        "auto_fallback_reason": auto.as_ref().err().map(|e| e.to_string()),
    });
    if a.json {
        crate::outln!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"adapters": rows, "cpu": cpu}))?
        );
        return Ok(());
    }
    if rows.is_empty() {
        crate::outln!("no wgpu adapters found");
    }
    for r in &rows {
        let l = &r["limits"];
        crate::outln!(
            "#{} {} ({}, {}{}){}\n    driver: {}\n    workgroup memory {} B, {} invocations/workgroup, {} workgroups/dim, storage binding {} MiB, {} storage buffers/stage, uniform offset align {}, shader-f16 {}",
            r["index"],
            r["name"].as_str().unwrap_or(""),
            r["backend"].as_str().unwrap_or(""),
            r["device_type"].as_str().unwrap_or(""),
            if r["software"] == true { ", software" } else { "" },
            if r["auto_choice"] == true { "   <- --backend auto" } else { "" },
            r["driver"].as_str().unwrap_or(""),
            l["max_compute_workgroup_storage_size"],
            l["max_compute_invocations_per_workgroup"],
            l["max_compute_workgroups_per_dimension"],
            l["max_storage_buffer_binding_size"].as_u64().unwrap_or(0) >> 20,
            l["max_storage_buffers_per_shader_stage"],
            l["min_uniform_buffer_offset_alignment"],
            if r["shader_f16"] == true { "yes" } else { "no" },
        );
    }
    crate::outln!(
        "cpu path: {} threads, AVX2+FMA {}{}",
        threads,
        if cpu["avx2_fma"] == true { "yes" } else { "no" },
        match &auto {
            Ok(_) => String::new(),
            Err(e) => format!("   <- --backend auto ({e})"),
        }
    );
    Ok(())
}

fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
