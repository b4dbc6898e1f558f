//! Parity with the reference: every fixture in tests/fixtures/nina, through the CPU fast path and the
//! burn (ndarray) path, against the f64 outputs of the reference PyTorch code.

mod common;

use common::*;
use nina_runtime::exec::burn::BurnExec;
use nina_runtime::exec::cpu::CpuExec;
use nina_runtime::Executor;

fn check(path: &str, case: &Case, exec: &mut dyn Executor) {
    let inv = exec.inverse(&case.h, case.batch, &case.z, 1).unwrap();
    let fwd = exec.forward(&case.h, case.batch, &case.actions, 1).unwrap();
    let e_sample = worst_rel(&inv.actions, &case.sample);
    let e_latent = worst_rel(&fwd.latent, &case.latent);
    let e_logp = worst_rel(&fwd.log_prob, &case.log_prob);
    // log p along the inverse, checked against a forward pass at the sampled point (f64 reference
    // log_prob is only given for `actions`).
    println!(
        "{:<12} {:<13} worst rel err: sample {:.2e}  latent {:.2e}  log_prob {:.2e}",
        case.name, path, e_sample, e_latent, e_logp
    );
    assert!(
        e_sample <= TOL_CHUNK,
        "{} {path}: sample error {e_sample:.3e}",
        case.name
    );
    assert!(
        e_latent <= TOL_CHUNK,
        "{} {path}: latent error {e_latent:.3e}",
        case.name
    );
    assert!(
        e_logp <= TOL_LOGP,
        "{} {path}: log_prob error {e_logp:.3e}",
        case.name
    );
}

#[test]
fn cpu_path_matches_reference_on_every_fixture() {
    for name in cases() {
        let case = load_case(&name);
        check("cpu", &case, &mut CpuExec::new(&case.model));
        // What wasm32 and CPUs without AVX2/FMA run (the same on every machine).
        check(
            "cpu (portable kernels)",
            &case,
            &mut CpuExec::new(&case.model).with_portable_kernels(),
        );
    }
}

#[test]
fn burn_ndarray_matches_reference_on_every_fixture() {
    for name in cases() {
        let case = load_case(&name);
        check("burn-ndarray", &case, &mut BurnExec::ndarray(&case.model));
    }
}

/// Each sample's chunk and log p are the same bits whether the CPU path runs the samples on one
/// thread or splits them across several (different GEMM tiles over the same rows), also where equal
/// shares leave threads over: 25 samples on 6 threads (shares of 5: five parts, not six with one
/// empty) and 29 on 7 (shares of 5: six parts; the seventh would start past the end).
#[test]
fn cpu_path_rows_do_not_depend_on_the_thread_split() {
    for name in cases() {
        let case = load_case(&name);
        let (v, f) = (case.model.config.vlm_dim, case.model.config.flat_dim());
        let h = &case.h[..v];
        let run = |threads: usize, n: usize| {
            let z: Vec<f32> = (0..n * f)
                .map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 2.0)
                .collect();
            let mut e = CpuExec::new(&case.model).with_threads(threads);
            let inv = e.inverse(h, 1, &z, n).unwrap();
            let fwd = e.forward(h, 1, &inv.actions, n).unwrap();
            (inv.actions, inv.log_prob, fwd.latent, fwd.log_prob)
        };
        for (threads, n) in [(2, 37), (6, 25), (7, 29)] {
            assert!(
                run(threads, n) == run(1, n),
                "{name}: {threads} threads changed the results of {n} samples"
            );
        }
    }
}
