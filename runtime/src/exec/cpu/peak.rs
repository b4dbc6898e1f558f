//! This machine's FMA peak, measured: what `nina bench` prints beside its records so each record's
//! GFLOP/s reads against what the core can do. A short loop of independent fused multiply-adds with
//! no loads (ten 8-lane AVX2 accumulators, enough to cover FMA latency on two ports), on the kernels
//! the CPU path itself would choose (the portable loop where AVX2/FMA is absent or
//! `NINA_CPU_PORTABLE=1`), on 1 thread and on `threads` threads at once.

use std::time::{Duration, Instant};

/// One measurement: the best of several rounds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Peak {
    /// How many threads ran the loop at once.
    pub threads: usize,
    /// Total GFLOP/s over all threads (a multiply-add is two flops).
    pub gflops: f64,
    /// `avx2-fma (10 x 8 lanes)` or `portable`.
    pub kernel: String,
}

const ACC: usize = 10;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_loop(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_set1_ps(0.0); ACC];
    for (i, a) in acc.iter_mut().enumerate() {
        *a = _mm256_set1_ps(i as f32 * 1e-3);
    }
    let m = _mm256_set1_ps(0.999_999);
    let b = _mm256_set1_ps(1e-7);
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, m, b);
        }
    }
    let mut out = [0f32; 8];
    let mut s = _mm256_setzero_ps();
    for a in acc {
        s = _mm256_add_ps(s, a);
    }
    _mm256_storeu_ps(out.as_mut_ptr(), s);
    out.iter().sum()
}

/// The portable kernels' counterpart: ten independent 8-lane chains the compiler may vectorise.
fn portable_loop(iters: u64) -> f32 {
    let mut acc = [[0f32; 8]; ACC];
    for (i, a) in acc.iter_mut().enumerate() {
        a.fill(i as f32 * 1e-3);
    }
    for _ in 0..iters {
        for a in acc.iter_mut() {
            for v in a.iter_mut() {
                *v = *v * 0.999_999 + 1e-7;
            }
        }
    }
    acc.iter().flatten().sum()
}

/// Flops of one iteration of either loop.
const FLOPS_PER_ITER: f64 = (ACC * 8 * 2) as f64;

fn run(fma: bool, iters: u64) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if fma {
        // SAFETY: `fma` is only true when the CPU reports AVX2 and FMA (`has_avx2_fma`).
        return unsafe { fma_loop(iters) };
    }
    let _ = fma;
    portable_loop(iters)
}

/// GFLOP/s of `threads` threads each running the loop for about `each` (best of 3 rounds).
pub fn fma_peak(threads: usize, each: Duration) -> Peak {
    let fma = super::fastmath::has_avx2_fma();
    let threads = threads.max(1);
    // Calibrate: iterations that take about `each` on one thread.
    let mut iters = 1u64 << 16;
    loop {
        let t = Instant::now();
        std::hint::black_box(run(fma, iters));
        let dt = t.elapsed();
        if dt >= each / 4 || iters > 1 << 40 {
            iters = ((iters as f64) * each.as_secs_f64() / dt.as_secs_f64().max(1e-9)) as u64;
            break;
        }
        iters *= 4;
    }
    let iters = iters.max(1);
    let mut best = 0.0f64;
    for _ in 0..3 {
        let t = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| std::hint::black_box(run(fma, iters)));
            }
        });
        let secs = t.elapsed().as_secs_f64();
        best = best.max(threads as f64 * iters as f64 * FLOPS_PER_ITER / secs / 1e9);
    }
    Peak {
        threads,
        gflops: best,
        kernel: if fma {
            format!("avx2-fma ({ACC} x 8 lanes)")
        } else {
            "portable".into()
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both loops compute the same chains (the FMA one rounds once per step), and a measurement is a
    /// positive, finite rate.
    #[test]
    fn the_loops_agree_and_the_rate_is_a_rate() {
        let (a, b) = (
            portable_loop(1000),
            run(super::super::fastmath::has_avx2_fma(), 1000),
        );
        assert!((a - b).abs() <= 1e-3 * a.abs().max(1.0), "{a} vs {b}");
        let p = fma_peak(1, Duration::from_millis(5));
        assert!(
            p.gflops.is_finite() && p.gflops > 0.0 && p.threads == 1,
            "{p:?}"
        );
    }
}
