//! The fused WGSL kernels: naga validates every file in shaders/ (as written and specialised for every
//! fixture), and every GPU path (fused WGSL, burn-wgpu) matches the reference fixtures, the CPU path,
//! and stays finite at extreme inputs. Runs on whatever wgpu adapter exists (lavapipe in CI). With
//! NINA_REQUIRE_ADAPTER=1 (set by tests/run.sh when lavapipe is installed) a missing adapter fails;
//! otherwise the GPU tests say so and pass on the CPU path alone.

mod common;

use common::*;
use nina_runtime::exec::burn::BurnExec;
use nina_runtime::exec::cpu::CpuExec;
use nina_runtime::exec::pack::{MlpLayout, TransLayout};
use nina_runtime::exec::wgsl::{shaders, WgslExec};
use nina_runtime::{Backbone, Executor, FlowConfig, NinaModel};

fn validate(label: &str, src: &str) -> Result<(), String> {
    let module = naga::front::wgsl::parse_str(src).map_err(|e| e.emit_to_string(src))?;
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| format!("{label}: {}", e.emit_to_string(src)))?;
    Ok(())
}

#[test]
fn naga_validates_every_shader_file() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shaders");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    files.sort();
    assert!(files.len() >= 6, "{files:?}");
    for f in &files {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        let src = std::fs::read_to_string(f).unwrap();
        // Every file in shaders/ is compiled into the runtime, so none can be forgotten.
        assert!(
            name == "common.wgsl"
                || name == "trans_common.wgsl"
                || shaders::KERNELS
                    .iter()
                    .any(|(n, s)| *n == name && *s == src),
            "{name} is not in shaders::KERNELS (or differs from the compiled-in copy)"
        );
        let full = match name.as_str() {
            "common.wgsl" => src.clone(),
            "trans_common.wgsl" => format!("{}\n{src}", shaders::COMMON),
            _ => shaders::with_prelude(&name, &src),
        };
        validate(&name, &full).unwrap_or_else(|e| panic!("{name} does not validate:\n{e}"));
        println!("naga ok: {name}");
    }
}

#[test]
fn a_broken_shader_fails_with_nagas_message() {
    let broken = shaders::MLP_FLOW.replace(
        "acc += x[i] * w[off + i * F + j];",
        "acc += x[i] * w[off + i * F + j]",
    );
    let err = validate(
        "mlp_flow.wgsl",
        &shaders::with_prelude("mlp_flow.wgsl", &broken),
    )
    .unwrap_err();
    assert!(err.contains("expected") && err.contains("wgsl:"), "{err}");
    let typed = shaders::CONTEXT.replace(
        "var acc = m[C * NCTX + o];",
        "var acc: u32 = m[C * NCTX + o];",
    );
    let err = validate(
        "context.wgsl",
        &shaders::with_prelude("context.wgsl", &typed),
    )
    .unwrap_err();
    assert!(err.contains("u32") && err.contains("f32"), "{err}");
    // The host refuses to specialise with a missing or unknown constant.
    let err = shaders::specialize(
        "context.wgsl",
        shaders::CONTEXT,
        &[("V", shaders::Value::U32(3))],
    )
    .unwrap_err();
    assert!(err.to_string().contains("no value for `C`"), "{err}");
}

/// The specialised sources of every kernel validate for every fixture shape and the paper presets.
#[test]
fn specialised_kernels_validate_for_every_model_shape() {
    let mut cfgs: Vec<FlowConfig> = cases().iter().map(|c| load_case(c).model.config).collect();
    cfgs.push(FlowConfig::nina_mlp());
    cfgs.push(FlowConfig::nina_transformer());
    for cfg in cfgs {
        for (name, src) in nina_runtime::exec::wgsl::specialised_sources(&cfg).unwrap() {
            validate(&name, &src).unwrap_or_else(|e| panic!("{} {name}:\n{e}", cfg.describe()));
        }
        // The layouts the host computes are consistent with the model sizes.
        match cfg.backbone {
            Backbone::Mlp => assert!(MlpLayout::new(&cfg).blk > 0),
            Backbone::Trans => assert!(TransLayout::new(&cfg).scr > 0),
        }
    }
}

fn check(path: &str, case: &Case, exec: &mut dyn Executor, cpu: &mut CpuExec) {
    let inv = exec.inverse(&case.h, case.batch, &case.z, 1).unwrap();
    let fwd = exec.forward(&case.h, case.batch, &case.actions, 1).unwrap();
    let e_s = worst_rel(&inv.actions, &case.sample);
    let e_l = worst_rel(&fwd.latent, &case.latent);
    let e_p = worst_rel(&fwd.log_prob, &case.log_prob);
    let c_inv = cpu.inverse(&case.h, case.batch, &case.z, 1).unwrap();
    let d_cpu = max_abs_diff(&inv.actions, &c_inv.actions);
    println!(
        "{:<12} {:<10} worst rel err: sample {e_s:.2e} latent {e_l:.2e} log_prob {e_p:.2e}; max |diff| vs cpu {d_cpu:.2e}; {} dispatches, {} submissions",
        case.name,
        path,
        exec.stats().dispatches,
        exec.stats().submissions
    );
    assert!(
        e_s <= TOL_CHUNK && e_l <= TOL_CHUNK && e_p <= TOL_LOGP,
        "{} {path}",
        case.name
    );
    // Against each other: both are within the tolerance of the f64 answer, so within twice of it.
    let scale: f32 = c_inv.actions.iter().fold(1.0, |m, v| m.max(v.abs()));
    assert!(
        d_cpu <= 2.0 * TOL_CHUNK as f32 * scale,
        "{} {path} vs cpu: {d_cpu}",
        case.name
    );
}

#[test]
fn fused_wgsl_matches_reference_and_cpu_on_every_fixture() {
    let Some(g) = gpu_or_skip("fused wgsl parity") else {
        return;
    };
    for name in cases() {
        let case = load_case(&name);
        let mut exec = pollster::block_on(WgslExec::new(&case.model, g.clone())).unwrap();
        check("wgsl", &case, &mut exec, &mut CpuExec::new(&case.model));
        let s = exec.stats();
        if case.model.config.backbone == Backbone::Mlp {
            assert_eq!(
                (s.dispatches, s.submissions),
                (2, 1),
                "NinA-MLP: 2 dispatches, 1 submission"
            );
        } else {
            assert_eq!(s.submissions, 1);
        }
    }
}

/// burn-wgpu runs the same burn Modules as burn-ndarray (checked on every fixture in parity.rs); here
/// the two smallest fixtures, one per kind, show the backend itself is right. Most of the time goes
/// into compiling burn's per-op kernels on the adapter (the paper-size fixtures took 10 minutes on
/// lavapipe for the same check), so each case says how long it took.
#[test]
fn burn_wgpu_matches_reference() {
    if gpu_or_skip("burn-wgpu parity").is_none() {
        return;
    }
    for name in ["mlp-t6d4", "trans-t4d3"] {
        let t0 = std::time::Instant::now();
        eprintln!("burn-wgpu parity: {name} ...");
        let case = load_case(name);
        let mut exec = BurnExec::wgpu(&case.model, None).unwrap();
        check(
            "burn-wgpu",
            &case,
            &mut exec,
            &mut CpuExec::new(&case.model),
        );
        eprintln!(
            "burn-wgpu parity: {name} done in {:.1} s",
            t0.elapsed().as_secs_f64()
        );
    }
}

/// |z| up to 10 and |h| up to 1e3 on random paper-size models: every path stays finite and the GPU
/// agrees with the CPU.
#[test]
fn outputs_stay_finite_at_extreme_inputs() {
    let g = gpu_or_skip("extreme inputs");
    for cfg in [FlowConfig::nina_mlp(), cases_trans_cfg()] {
        let model = NinaModel::random(cfg.clone(), 7).unwrap();
        let (v, f) = (cfg.vlm_dim, cfg.flat_dim());
        let n = 4;
        let h: Vec<f32> = (0..n * v)
            .map(|i| if i % 3 == 0 { 1e3 } else { -7e2 } * ((i % 7) as f32 - 3.0) / 3.0)
            .collect();
        let z: Vec<f32> = (0..n * f)
            .map(|i| if i % 2 == 0 { 10.0 } else { -10.0 })
            .collect();
        let mut paths: Vec<(String, Box<dyn Executor>)> =
            vec![("cpu".into(), Box::new(CpuExec::new(&model)))];
        if let Some(g) = &g {
            paths.push((
                "wgsl".into(),
                Box::new(pollster::block_on(WgslExec::new(&model, g.clone())).unwrap()),
            ));
        }
        let mut outs = Vec::new();
        for (p, mut e) in paths {
            let inv = e.inverse(&h, n, &z, 1).unwrap();
            assert!(
                inv.actions.iter().all(|v| v.is_finite()),
                "{p}: non-finite sample"
            );
            assert!(
                inv.log_prob.iter().all(|v| v.is_finite()),
                "{p}: non-finite log p"
            );
            let fwd = e.forward(&h, n, &inv.actions, 1).unwrap();
            assert!(
                fwd.latent
                    .iter()
                    .chain(&fwd.log_prob)
                    .all(|v| v.is_finite()),
                "{p}: non-finite forward"
            );
            outs.push((p, inv));
        }
        if let [(_, a), (_, b)] = &outs[..] {
            let scale = a.actions.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let d = max_abs_diff(&a.actions, &b.actions);
            println!(
                "{}: |z|=10, |h|<=1e3: max |cpu - wgsl| {d:.2e} (scale {scale:.1})",
                cfg.describe()
            );
            assert!(d <= 1e-3 * scale, "cpu vs wgsl at extreme inputs: {d}");
        }
    }
}

/// A Transformer big enough to exercise several heads and sub-blocks, small enough for a debug test.
fn cases_trans_cfg() -> FlowConfig {
    FlowConfig {
        n_layers: 4,
        affine_dim: 64,
        block_depth: 2,
        n_heads: 4,
        ..FlowConfig::nina_transformer()
    }
}

#[test]
fn probe_round_trip_is_exact() {
    let Some(g) = gpu_or_skip("probe_round_trip_is_exact") else {
        return;
    };
    let probe = pollster::block_on(nina_runtime::exec::wgsl::Probe::new(g, 70)).unwrap();
    let x: Vec<f32> = (0..70).map(|i| i as f32 * 0.25 - 3.0).collect();
    for _ in 0..3 {
        let y = pollster::block_on(probe.run(&x)).unwrap();
        let want: Vec<f32> = x.iter().map(|v| v + 1.0).collect();
        assert_eq!(y, want);
    }
    let e = pollster::block_on(probe.run(&x[..3]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("expected 70 values"), "{e}");
}

/// The fields of `struct NAME { ... }` in `src` (Rust or WGSL), as (name, type), comments dropped.
fn struct_fields(src: &str, name: &str) -> Vec<(String, String)> {
    let start = src
        .find(&format!("struct {name} {{"))
        .unwrap_or_else(|| panic!("no struct {name}"));
    let body = &src[start..];
    let body = &body[body.find('{').unwrap() + 1..body.find('}').unwrap()];
    body.lines()
        .map(|l| l.split("//").next().unwrap().trim())
        .filter(|l| !l.is_empty())
        .map(|l| {
            let l = l.trim_end_matches(',').trim_start_matches("pub ");
            let (n, t) = l.split_once(':').unwrap();
            (n.trim().to_string(), t.trim().to_string())
        })
        .collect()
}

/// The uniforms are declared once per family in WGSL (trans_common.wgsl for the four Transformer
/// kernels; context and mlp_flow each their own) and once on the host: the same fields, in order,
/// all u32 (so the sizes agree too).
#[test]
fn the_kernels_uniforms_match_the_host_structs() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let host = |f: &str| std::fs::read_to_string(root.join("src/exec/wgsl").join(f)).unwrap();
    let pairs = [
        (
            shaders::TRANS_COMMON,
            "trans_common.wgsl",
            host("trans.rs"),
            "StepParams",
        ),
        (shaders::CONTEXT, "context.wgsl", host("host.rs"), "Params"),
        (
            shaders::MLP_FLOW,
            "mlp_flow.wgsl",
            host("host.rs"),
            "Params",
        ),
    ];
    for (wgsl, file, rust, rust_name) in &pairs {
        let w = struct_fields(wgsl, "Params");
        let r = struct_fields(rust, rust_name);
        assert!(w.len() >= 4, "{file}: {w:?}");
        let names = |v: &[(String, String)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
        assert_eq!(
            names(&w),
            names(&r),
            "{file}'s Params and the host's {rust_name}"
        );
        for (n, t) in w.iter().chain(&r) {
            assert_eq!(t, "u32", "{file} / {rust_name}: field {n} is {t}");
        }
    }
    // The four Transformer kernels declare no uniform of their own: the prelude's is the one.
    for (name, src) in shaders::KERNELS
        .iter()
        .filter(|(n, _)| n.starts_with("trans_"))
    {
        assert!(
            !src.contains("struct Params"),
            "{name} declares its own Params"
        );
        assert!(
            !src.contains("@binding(0)") && !src.contains("@binding(1)"),
            "{name} redeclares bindings 0-1"
        );
    }
}
