//! Every WGSL kernel against the CPU function it must match, one kernel at a time (as llm.c's
//! dev/cuda holds each kernel beside its CPU reference), so a failure names the kernel, the flow step
//! and the sub-block, not a fixture. The GPU runs the context kernel and then only the first i flow
//! dispatches (`WgslExec::run_partial`), and its buffers are read back after each; the CPU path records
//! the same row at the same points (`CpuExec::context_values`, `CpuExec::trace_transformer`).
//!
//! - context.wgsl: the per-observation context, against the CPU path's context;
//! - mlp_flow.wgsl (inverse, forward): the whole MLP flow is one kernel, against the CPU path's call;
//! - trans_embed, trans_ln_linear (qkv, ffn), trans_attn, trans_out: every dispatch of every step and
//!   sub-block, on the state x and the scratch rows E, QKV and G;
//! - probe.wgsl: exact, in tests/wgsl.rs (`probe_round_trip_is_exact`).

mod common;

use common::*;
use nina_runtime::exec::cpu::CpuExec;
use nina_runtime::exec::pack::TransLayout;
use nina_runtime::exec::wgsl::WgslExec;
use nina_runtime::{Backbone, Executor, FlowConfig, NinaModel};

/// Relative to max(1, |cpu|): the two paths sum in different orders in f32.
const TOL: f64 = 2e-4;

fn worst(gpu: &[f32], cpu: &[f32]) -> (f64, usize) {
    assert_eq!(gpu.len(), cpu.len(), "length");
    gpu.iter()
        .zip(cpu)
        .enumerate()
        .map(|(i, (g, c))| ((*g as f64 - *c as f64).abs() / (c.abs() as f64).max(1.0), i))
        .fold((0.0, 0), |a, b| if b.0 > a.0 { b } else { a })
}

fn expect(what: &str, gpu: &[f32], cpu: &[f32], failures: &mut Vec<String>) {
    let (e, i) = worst(gpu, cpu);
    if !(e <= TOL) {
        // written so that NaN fails too
        failures.push(format!(
            "{what}: worst relative error {e:.2e} at index {i} (gpu {}, cpu {})",
            gpu[i], cpu[i]
        ));
    }
}

/// Models with every kernel in play: the reference fixtures of both backbones, and a Transformer with
/// several heads, sub-blocks and steps.
fn models() -> Vec<(String, NinaModel)> {
    let mut out: Vec<(String, NinaModel)> = cases()
        .into_iter()
        .map(|n| {
            let c = load_case(&n);
            (format!("fixture {n}"), c.model)
        })
        .collect();
    let cfg = FlowConfig {
        n_layers: 3,
        affine_dim: 64,
        block_depth: 2,
        n_heads: 4,
        ..FlowConfig::nina_transformer()
    };
    out.push((
        "random K=3 N=2 heads=4".into(),
        NinaModel::random(cfg, 11).unwrap(),
    ));
    out
}

fn inputs(m: &NinaModel, seed: usize) -> (Vec<f32>, Vec<f32>) {
    let (v, f) = (m.config.vlm_dim, m.config.flat_dim());
    let h = (0..v)
        .map(|i| (((i * 37 + seed * 11) % 97) as f32 / 48.5 - 1.0) * 1.5)
        .collect();
    let z = (0..f)
        .map(|i| (((i * 53 + seed * 7) % 89) as f32 / 44.5 - 1.0) * 2.0)
        .collect();
    (h, z)
}

#[test]
fn every_kernel_matches_its_cpu_reference() {
    let Some(g) = gpu_or_skip("per-kernel tests") else {
        return;
    };
    let mut failures = Vec::new();
    let mut checked = std::collections::BTreeMap::<String, usize>::new();
    for (name, model) in models() {
        let cfg = &model.config;
        let cpu = CpuExec::new(&model).with_portable_kernels();
        let mut gpu = pollster::block_on(WgslExec::new(&model, g.clone())).unwrap();
        let (h, z) = inputs(&model, 1);
        // context.wgsl
        let s = pollster::block_on(gpu.run_partial(&h, &z, false, 0)).unwrap();
        expect(
            &format!("context.wgsl for {name}"),
            &s.ctx,
            &cpu.context_values(&h),
            &mut failures,
        );
        *checked.entry("context.wgsl".into()).or_default() += 1;
        match cfg.backbone {
            Backbone::Mlp => {
                for forward in [false, true] {
                    let s = pollster::block_on(gpu.run_partial(&h, &z, forward, 1)).unwrap();
                    let mut c = CpuExec::new(&model).with_portable_kernels();
                    let (x, lp) = if forward {
                        let o = c.forward(&h, 1, &z, 1).unwrap();
                        (o.latent, o.log_prob)
                    } else {
                        let o = c.inverse(&h, 1, &z, 1).unwrap();
                        (o.actions, o.log_prob)
                    };
                    let k = if forward {
                        "mlp_flow.wgsl (forward)"
                    } else {
                        "mlp_flow.wgsl (inverse)"
                    };
                    expect(&format!("{k} for {name}: x"), &s.x, &x, &mut failures);
                    expect(
                        &format!("{k} for {name}: log p"),
                        &[s.log_det],
                        &lp,
                        &mut failures,
                    );
                    *checked.entry(k.into()).or_default() += 1;
                }
            }
            Backbone::Trans => {
                let l = TransLayout::new(cfg);
                let (hh, t2) = (cfg.affine_dim, cfg.half_tokens());
                for inverse in [true, false] {
                    let trace = cpu.trace_transformer(&h, &z, inverse);
                    assert_eq!(
                        trace.len(),
                        cfg.n_layers * (3 + 2 * cfg.block_depth),
                        "{name}"
                    );
                    for (i, t) in trace.iter().enumerate() {
                        let s =
                            pollster::block_on(gpu.run_partial(&h, &z, !inverse, i + 1)).unwrap();
                        let dir = if inverse { "inverse" } else { "forward" };
                        let what = format!(
                            "{} ({dir}) at step {}{} for {name}",
                            t.kernel,
                            t.step,
                            t.sub
                                .map(|j| format!(", sub-block {j}"))
                                .unwrap_or_default()
                        );
                        let e = &s.scratch[..t2 * hh];
                        match t.kernel {
                            "trans_embed.wgsl" => {
                                expect(&format!("{what}: x"), &s.x, &t.values, &mut failures);
                                expect(&format!("{what}: E"), e, &t.extra, &mut failures);
                            }
                            "trans_ln_linear.wgsl (qkv)" => expect(
                                &format!("{what}: QKV"),
                                &s.scratch[l.s_qkv..l.s_qkv + t2 * 3 * hh],
                                &t.values,
                                &mut failures,
                            ),
                            "trans_attn.wgsl" => {
                                expect(&format!("{what}: E"), e, &t.values, &mut failures)
                            }
                            "trans_ln_linear.wgsl (ffn)" => expect(
                                &format!("{what}: G"),
                                &s.scratch[l.s_g..l.s_g + t2 * 4 * hh],
                                &t.values,
                                &mut failures,
                            ),
                            "trans_out.wgsl" => {
                                expect(&format!("{what}: x"), &s.x, &t.values, &mut failures)
                            }
                            other => panic!("unknown kernel {other}"),
                        }
                        *checked.entry(t.kernel.into()).or_default() += 1;
                    }
                }
            }
        }
    }
    println!("checked, per kernel: {checked:?}");
    for k in [
        "context.wgsl",
        "mlp_flow.wgsl (inverse)",
        "mlp_flow.wgsl (forward)",
        "trans_embed.wgsl",
        "trans_ln_linear.wgsl (qkv)",
        "trans_attn.wgsl",
        "trans_ln_linear.wgsl (ffn)",
        "trans_out.wgsl",
    ] {
        assert!(
            checked.get(k).is_some_and(|&n| n > 0),
            "{k} was never checked"
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
